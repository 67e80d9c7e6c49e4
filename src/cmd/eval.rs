//! `pleura eval`: leave-one-out evaluation over subjects with the paper's
//! metrics; JSON, PNG plots and a table on stdout.

use std::path::{Path, PathBuf};

use pleura::config::PleuraConfig;
use pleura::eval::{
    evaluate_with, plot, thresholds_mm, EvalReport, ModelKind, Ratioing, SideSolver,
};

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub set: super::dataset::SetArgs,
    /// Simulated annotation noise on the truth pixels for the single- vs
    /// two-view comparison (px RMS per axis; use 0 for annotated data).
    #[arg(long, default_value_t = 1.5, value_parser = super::args::pixels)]
    pub click_noise_px: f64,
    /// Output folder (default `<DIR>/eval-<mode>-<keypoints>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Score every capture with the given ratios (the configured ones, or
    /// `--ratios`) instead of leave-one-out fits.
    #[arg(long)]
    pub no_fit: bool,
    /// Ratios file (JSON or TOML): the fits' start, or with `--no-fit` the
    /// ratios scored.
    #[arg(long)]
    pub ratios: Option<PathBuf>,
    /// With `--no-fit`: a target-model file to score (`fit --model-kind linear`).
    #[arg(long)]
    pub target_model: Option<PathBuf>,
}

pub fn print_skipped(skipped: &[(String, String)]) {
    if skipped.is_empty() {
        return;
    }
    println!("skipped {} capture(s):", skipped.len());
    for (d, why) in skipped {
        println!("  {d}: {why}");
    }
}

/// One row per target, then T1, T2, T4 pooled, then all.
fn print_rows(
    per_target: &std::collections::BTreeMap<String, pleura::eval::Stats>,
    paper_targets: &pleura::eval::Stats,
    overall: &pleura::eval::Stats,
) {
    for (n, s) in per_target {
        println!("{}", fmt_stats(n, s));
    }
    println!("{}", fmt_stats("T1,T2,T4", paper_targets));
    println!("{}", fmt_stats("all", overall));
}

fn fmt_stats(label: &str, s: &pleura::eval::Stats) -> String {
    let at = |t: f64| {
        s.success
            .iter()
            .find(|(x, _)| (*x - t).abs() < 1e-9)
            .map_or(f64::NAN, |(_, v)| v * 100.0)
    };
    format!(
        "{label:<8} {:>4} {:>6} {:>7} {:>8} {:>10}  {:>6.2} ± {:<6.2} {:>6.2} ± {:<6.2} {:>5.0} % {:>5.0} %",
        s.cases,
        s.placed,
        s.refused,
        s.off_body,
        s.wrong_side,
        s.position_mm.mean,
        s.position_mm.sd,
        s.orientation_deg.mean,
        s.orientation_deg.sd,
        at(10.0),
        at(25.0)
    )
}

pub fn print_report(r: &EvalReport, skipped: usize) {
    println!(
        "{} over {} subjects ({} captures, {} skipped), mode {}, side solver {:?}",
        match r.ratioing {
            Ratioing::LeaveOneOut => "leave-one-out",
            Ratioing::LinearLeaveOneOut => "leave-one-out, target model past two ratios",
            Ratioing::Given => "the given ratios (no fit)",
        },
        r.subjects,
        r.captures,
        skipped,
        r.mode.name(),
        r.side_solver
    );
    println!(
        "target   cases placed refused off-body wrong-side  position (mm)   orientation (°)  ≤10 mm ≤25 mm"
    );
    print_rows(&r.per_target, &r.paper_targets, &r.overall);
    if let Some(f) = &r.floor {
        println!(
            "the generator's floor (an oracle that knows every measurement but not the intercostal draws), same targets:"
        );
        print_rows(&f.per_target, &f.paper_targets, &f.overall);
    }
    println!(
        "orientation decomposed (°, mean ± sd over placed targets): estimation at the truth | estimation at the placement | true normal's change truth → placement"
    );
    let dec = |n: &str, s: &pleura::eval::Stats| {
        let m = |x: &pleura::eval::Summary| {
            if x.n == 0 {
                "       —      ".to_owned()
            } else {
                format!("{:6.2} ± {:5.2}", x.mean, x.sd)
            }
        };
        println!(
            "  {n:<8} {} | {} | {}",
            m(&s.normal_at_truth_deg),
            m(&s.normal_at_placement_deg),
            m(&s.normal_shift_deg)
        );
    };
    for (n, s) in &r.per_target {
        dec(n, s);
    }
    dec("T1,T2,T4", &r.paper_targets);
    dec("all", &r.overall);
    let bad: Vec<&pleura::eval::TargetScore> = r
        .scores
        .iter()
        .filter(|s| s.off_body || s.wrong_side)
        .collect();
    for s in bad.iter().take(20) {
        println!(
            "  {} {}: {}{}",
            s.case,
            s.target,
            s.skin_distance_mm
                .map_or_else(String::new, |d| format!("{d:.0} mm from the true skin")),
            if s.wrong_side {
                ", on the other side"
            } else {
                ""
            }
        );
    }
    if bad.len() > 20 {
        println!("  … and {} more (eval.json)", bad.len() - 20);
    }
    println!("ground truth from clicks (single view vs two views), pixel error / 3D error:");
    for (setup, g) in &r.ground_truth_setups {
        let px: Vec<String> = g
            .pixel_error
            .iter()
            .map(|(c, s)| {
                format!(
                    "{c} {:.2} ± {:.2} px (median {:.2})",
                    s.mean, s.sd, s.median
                )
            })
            .collect();
        println!(
            "  {setup:<9} {}; 3D {:.2} ± {:.2} mm (median {:.2}, n={})",
            px.join(", "),
            g.error_3d_mm.mean,
            g.error_3d_mm.sd,
            g.error_3d_mm.median,
            g.error_3d_mm.n
        );
    }
}

/// A figure as `<path>` (PNG) and beside it as SVG.
fn write_png(path: &Path, c: &plot::Figure) -> Result<(), Failure> {
    let img = pleura_camera::ColorImage {
        width: c.width,
        height: c.height,
        rgb: c.rgb.clone(),
    };
    let bytes = pleura_camera::replay::encode_png_rgb(&img).map_err(Failure::other)?;
    std::fs::write(path, bytes)
        .map_err(|e| Failure::other(anyhow::anyhow!("writing {}: {e}", path.display())))?;
    let svg = path.with_extension("svg");
    std::fs::write(&svg, &c.svg)
        .map_err(|e| Failure::other(anyhow::anyhow!("writing {}: {e}", svg.display())))
}

/// Write `eval.json` and the figures into `out`.
pub fn write_outputs(
    out: &Path,
    r: &EvalReport,
    skipped: &[(String, String)],
    label: &str,
) -> Result<(), Failure> {
    std::fs::create_dir_all(out)
        .map_err(|e| Failure::other(anyhow::anyhow!("creating {}: {e}", out.display())))?;
    let json = serde_json::json!({
        "keypoints": label,
        "skipped": skipped.iter().map(|(d, w)| serde_json::json!({"capture": d, "why": w})).collect::<Vec<_>>(),
        "report": r,
    });
    std::fs::write(
        out.join("eval.json"),
        serde_json::to_string_pretty(&json).map_err(Failure::other)? + "\n",
    )
    .map_err(|e| Failure::other(anyhow::anyhow!("writing eval.json: {e}")))?;
    let th = thresholds_mm();
    let mut rows: Vec<(String, Vec<f64>)> = r
        .per_target
        .iter()
        .map(|(n, s)| (n.clone(), s.success.iter().map(|(_, v)| *v).collect()))
        .collect();
    rows.push((
        "all".to_owned(),
        r.overall.success.iter().map(|(_, v)| *v).collect(),
    ));
    let title = format!("success rate (%), {} mode, {label}", r.mode.name());
    write_png(
        &out.join("success_heatmap.png"),
        &plot::heat_map(&title, &rows, &th),
    )?;
    let group = |f: &dyn Fn(&pleura::eval::TargetScore) -> Option<f64>| -> Vec<(String, Vec<f64>)> {
        r.per_target
            .keys()
            .map(|n| {
                (
                    n.clone(),
                    r.scores
                        .iter()
                        .filter(|s| &s.target == n && s.ok)
                        .filter_map(f)
                        .collect(),
                )
            })
            .collect()
    };
    write_png(
        &out.join("position_error.png"),
        &plot::box_plot("position error", "mm", &group(&|s| s.position_error_mm)),
    )?;
    write_png(
        &out.join("orientation_error.png"),
        &plot::box_plot(
            "orientation error",
            "degrees",
            &group(&|s| s.orientation_error_deg),
        ),
    )?;
    // The orientation error and its parts, pooled over the placed targets.
    let pooled = |f: &dyn Fn(&pleura::eval::TargetScore) -> Option<f64>| -> Vec<f64> {
        r.scores.iter().filter(|s| s.ok).filter_map(f).collect()
    };
    write_png(
        &out.join("orientation_decomposed.png"),
        &plot::box_plot(
            "orientation error decomposed",
            "degrees",
            &[
                ("error".to_owned(), pooled(&|s| s.orientation_error_deg)),
                ("est@truth".to_owned(), pooled(&|s| s.normal_at_truth_deg)),
                (
                    "est@placed".to_owned(),
                    pooled(&|s| s.normal_at_placement_deg),
                ),
                ("shift".to_owned(), pooled(&|s| s.normal_shift_deg)),
            ],
        ),
    )?;
    // Each target's position error beside the generator's floor.
    if let Some(floor) = &r.floor_scores {
        let mut groups = Vec::new();
        for (n, g) in group(&|s| s.position_error_mm) {
            let f: Vec<f64> = floor
                .iter()
                .filter(|s| s.target == n)
                .filter_map(|s| s.position_error_mm)
                .collect();
            groups.push((n.clone(), g));
            groups.push((format!("{n} fl"), f));
        }
        write_png(
            &out.join("position_vs_floor.png"),
            &plot::box_plot("position error and the floor (fl)", "mm", &groups),
        )?;
    }
    // The paper's figure: ground truth from one camera vs from both, each
    // back-projected into a camera's image.
    let mut gt_groups = Vec::new();
    if let Some(two) = r.ground_truth_setups.get("two-view") {
        for (cam, two_errors) in &two.pixel_errors {
            if let Some(one) = r.ground_truth_setups.get(cam) {
                gt_groups.push((
                    cam.clone(),
                    one.pixel_errors.get(cam).cloned().unwrap_or_default(),
                ));
            }
            gt_groups.push((
                format!("2v>{}", cam.trim_start_matches("cam")),
                two_errors.clone(),
            ));
        }
    }
    write_png(
        &out.join("gt_pixel_error.png"),
        &plot::box_plot("ground truth, 1 vs 2 views", "px", &gt_groups),
    )?;
    Ok(())
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options_with(
        cfg,
        args.set.mode,
        args.ratios.as_deref(),
        args.target_model.as_deref(),
    )?;
    args.set.check_model(opts.mode)?;
    let ratioing = match (args.no_fit, args.set.model_kind) {
        (true, _) => Ratioing::Given,
        (false, ModelKind::Ratios) => Ratioing::LeaveOneOut,
        (false, ModelKind::Linear) => Ratioing::LinearLeaveOneOut,
    };
    if args.target_model.is_some() && !args.no_fit {
        return Err(Failure::config(anyhow::anyhow!(
            "--target-model names a fitted model to score: it needs --no-fit (leave-one-out fits its own)"
        )));
    }
    let label = args
        .set
        .keypoints
        .clone()
        .unwrap_or_else(|| "keypoints".to_owned());
    let out = args.out.clone().unwrap_or_else(|| {
        args.set.dir.join(format!(
            "eval-{}{}-{}",
            opts.mode.name(),
            if ratioing == Ratioing::LinearLeaveOneOut || opts.linear.is_some() {
                "-linear"
            } else {
                ""
            },
            label
        ))
    });
    // The output folder before the work, not after it.
    if out.exists() && !out.is_dir() {
        return Err(Failure::config(anyhow::anyhow!(
            "--out {} exists and is not a folder",
            out.display()
        )));
    }
    std::fs::create_dir_all(&out)
        .map_err(|e| Failure::config(anyhow::anyhow!("creating {}: {e}", out.display())))?;
    let solver = args
        .set
        .side_solver
        .unwrap_or_else(|| SideSolver::for_mode(opts.mode));
    let loaded = super::dataset::load(
        &args.set.dir,
        args.set.keypoints.as_deref(),
        &opts,
        args.click_noise_px,
        &cfg.cell,
    )?;
    print_skipped(&loaded.skipped);
    if loaded.cases.is_empty() {
        return Err(Failure::data(anyhow::anyhow!(
            "no usable capture in {}",
            args.set.dir.display()
        )));
    }
    let subjects: std::collections::BTreeSet<&str> =
        loaded.cases.iter().map(|c| c.subject.as_str()).collect();
    if subjects.len() < 2 && ratioing != Ratioing::Given {
        // Leave-one-out of one subject trains on nothing.
        return Err(Failure::data(anyhow::anyhow!(
            "leave-one-out needs captures of at least two subjects; {} has {} (--no-fit scores the given ratios)",
            args.set.dir.display(),
            subjects.len()
        )));
    }
    let report = evaluate_with(&loaded.cases, &opts, solver, ratioing);
    print_report(&report, loaded.skipped.len());
    write_outputs(&out, &report, &loaded.skipped, &label)?;
    println!("wrote {}", out.display());
    Ok(0)
}
