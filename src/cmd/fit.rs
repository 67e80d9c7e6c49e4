//! `pleura fit`: fit the ratio models on an evaluation set.

use std::path::{Path, PathBuf};

use pleura::config::PleuraConfig;
use pleura::eval::linear::{fit_linear, LinearFit};
use pleura::eval::{case_samples, fit_ratios, FitReport, ModelKind, SideSolver};
use pleura::method::RatioSet;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub set: super::dataset::SetArgs,
    /// File to write: the ratios (JSON, read by `localize --ratios` and
    /// the config's `ratios_file`) or with `--model-kind linear` the target
    /// model (read by `localize --target-model` and `target_model_file`).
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

pub fn print_linear(fit: &LinearFit) {
    println!("fit (target model: linear, features chosen by leave-one-subject-out):");
    for (g, f) in &fit.groups {
        let chosen = if f.chosen.is_empty() {
            "none (the two ratios)".to_owned()
        } else {
            format!("{} (λ {})", f.chosen.join(" + "), f.lambda)
        };
        println!(
            "  {g}: {} samples of {} subjects ({} without features) → {chosen}",
            f.samples, f.subjects, f.without_features
        );
        let mut seen = std::collections::BTreeSet::new();
        for c in &f.candidates {
            // Each feature set once, at its best penalty.
            if !seen.insert(c.features.clone()) {
                continue;
            }
            let name = if c.features.is_empty() {
                "(none)".to_owned()
            } else {
                c.features.join(" + ")
            };
            println!(
                "      {name:<42} λ {:<6} {:6.2} mm  (best + {:.2} ± {:.2} mm)",
                c.lambda, c.loo_mean_mm, c.over_best_mm, c.over_best_se_mm
            );
        }
    }
    for w in &fit.warnings {
        println!("  warning: {w}");
    }
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options(cfg, args.set.mode, None)?;
    args.set.check_model(opts.mode)?;
    let solver = args
        .set
        .side_solver
        .unwrap_or_else(|| SideSolver::for_mode(opts.mode));
    let out = args.out.clone().unwrap_or_else(|| {
        args.set.dir.join(format!(
            "{}-{}-{}.json",
            match args.set.model_kind {
                ModelKind::Ratios => "ratios",
                ModelKind::Linear => "target-model",
            },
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
        .flat_map(|c| {
            case_samples(c, &opts)
                .into_iter()
                .map(|(n, s)| (c.subject.clone(), n, s))
        })
        .collect();
    if samples.is_empty() {
        return Err(Failure::data(anyhow::anyhow!(
            "no capture in {} gave a sample to fit (no placed keypoints with truth)",
            args.set.dir.display()
        )));
    }
    let (text, fit) = match args.set.model_kind {
        ModelKind::Ratios => {
            let plain: Vec<_> = samples.into_iter().map(|(_, n, s)| (n, s)).collect();
            let rep = fit_ratios(&plain, &opts.ratios, solver);
            print_fit(&rep);
            (
                ratios_json(&rep.ratios),
                serde_json::to_value(&rep).map_err(Failure::other)?,
            )
        }
        ModelKind::Linear => {
            let fit = fit_linear(&samples, &opts.ratios);
            print_linear(&fit);
            (
                fit.model.to_json(),
                serde_json::to_value(&fit).map_err(Failure::other)?,
            )
        }
    };
    write(&out, &text)?;
    let report = out.with_extension("report.json");
    write(
        &report,
        &(serde_json::to_string_pretty(&serde_json::json!({
            "captures": loaded.cases.len(),
            "skipped": loaded.skipped,
            "fit": fit,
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
