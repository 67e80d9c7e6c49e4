//! `pleura fit`: fit the ratio models on an evaluation set.

use std::path::{Path, PathBuf};

use pleura::config::PleuraConfig;
use pleura::eval::{case_samples, fit_ratios, FitReport, SideSolver};
use pleura::method::RatioSet;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub set: super::dataset::SetArgs,
    /// Ratios file to write (JSON, read by `localize --ratios` and the config).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `{"T1": [r1, r2], ...}`: the format `RatioSet::parse` reads.
pub fn ratios_json(r: &RatioSet) -> String {
    format!(
        "{{\n  \"T1\": [{}, {}],\n  \"T2\": [{}, {}],\n  \"T4\": [{}, {}]\n}}\n",
        r.t1.r1, r.t1.r2, r.t2.r1, r.t2.r2, r.t4.r1, r.t4.r2
    )
}

pub fn print_fit(rep: &FitReport) {
    println!("fit (side solver {:?}):", rep.side_solver);
    for (g, f) in &rep.groups {
        println!(
            "  {g}: {} samples → r1 {:.5}, r2 {:.5}",
            f.samples, f.ratios[0], f.ratios[1]
        );
        for (k, [mean, rms]) in &f.objective_mm {
            let r = match k.as_str() {
                "least_squares" => f.least_squares,
                "sgd" => f.sgd,
                "levenberg_marquardt" => f.levenberg_marquardt,
                "closed_form" => f.closed_form,
                _ => None,
            };
            let rs = r.map_or(String::new(), |r| format!(" at ({:.5}, {:.5})", r[0], r[1]));
            println!("      {k:<20} mean {mean:6.2} mm, rms {rms:6.2} mm{rs}");
        }
    }
    for w in &rep.warnings {
        println!("  warning: {w}");
    }
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options(cfg, args.set.mode, None)?;
    let solver = args
        .set
        .side_solver
        .unwrap_or_else(|| SideSolver::for_mode(opts.mode));
    let out = args.out.clone().unwrap_or_else(|| {
        args.set.dir.join(format!(
            "ratios-{}-{}.json",
            opts.mode.name(),
            args.set.keypoints.as_deref().unwrap_or("keypoints")
        ))
    });
    if out.is_dir() {
        return Err(Failure::config(anyhow::anyhow!(
            "--out {} is a folder; it names the ratios file to write",
            out.display()
        )));
    }
    let loaded = super::dataset::load(
        &args.set.dir,
        args.set.keypoints.as_deref(),
        &opts,
        0.0,
        &cfg.cell,
    )?;
    super::eval::print_skipped(&loaded.skipped);
    if loaded.cases.is_empty() {
        // Writing the starting ratios as if fitted would be a silent
        // wrong answer.
        return Err(Failure::data(anyhow::anyhow!(
            "no usable capture in {}: nothing to fit",
            args.set.dir.display()
        )));
    }
    let samples: Vec<_> = loaded
        .cases
        .iter()
        .flat_map(|c| case_samples(c, &opts))
        .collect();
    if samples.is_empty() {
        return Err(Failure::data(anyhow::anyhow!(
            "no capture in {} gave a sample to fit (no placed keypoints with truth)",
            args.set.dir.display()
        )));
    }
    let rep = fit_ratios(&samples, &opts.ratios, solver);
    print_fit(&rep);
    write(&out, &ratios_json(&rep.ratios))?;
    let report = out.with_extension("report.json");
    write(
        &report,
        &(serde_json::to_string_pretty(&serde_json::json!({
            "captures": loaded.cases.len(),
            "skipped": loaded.skipped,
            "fit": rep,
        }))
        .map_err(Failure::other)?
            + "\n"),
    )?;
    println!("wrote {} and {}", out.display(), report.display());
    Ok(0)
}

fn write(path: &Path, text: &str) -> Result<(), Failure> {
    std::fs::write(path, text)
        .map_err(|e| Failure::other(anyhow::anyhow!("writing {}: {e}", path.display())))
}
