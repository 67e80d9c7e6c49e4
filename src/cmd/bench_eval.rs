//! `pleura bench-eval`: synthesise N subjects in memory, prepare every
//! capture, fit and run the leave-one-out evaluation; prints the time of
//! each stage and the ratio to the goal.

use std::time::Instant;

use pleura::config::PleuraConfig;
use pleura::eval::{evaluate, prepare_case, Case, SideSolver};
use pleura::method::Mode;
use pleura::synth::anatomy::SynthPosture;
use pleura::synth::render_subject;

use super::Failure;

/// The goal for synth + fit + LOO eval of 300 subjects on 2 cores.
const GOAL_S: f64 = 60.0;

#[derive(clap::Args)]
pub struct Args {
    /// Subjects, 2 to 10 000.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(2..=10_000))]
    pub subjects: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Also render the colour images (nothing in the evaluation reads them).
    #[arg(long)]
    pub with_color: bool,
    /// `general` or `paper` (default: the configuration's population).
    #[arg(long)]
    pub population: Option<pleura::synth::anatomy::PopulationPreset>,
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let opts = super::options(cfg, args.mode, None)?;
    let t_all = Instant::now();
    let mut synth = cfg.synth.resolved();
    if let Some(p) = args.population {
        synth.population = p.population();
    }
    synth.threads = 1;
    synth.render_color = args.with_color;
    let mut single = opts;
    single.threads = 1;
    let jobs: Vec<(u64, SynthPosture)> = (0..args.subjects)
        .flat_map(|i| [(i, SynthPosture::Front), (i, SynthPosture::Side)])
        .collect();
    let workers = opts.threads.max(1).min(jobs.len().max(1));
    let done = super::pool::run_indexed("bench-eval", jobs.len(), workers, |k| {
        let (i, posture) = jobs[k];
        let t0 = Instant::now();
        let sc = render_subject(&synth, args.seed, i, posture);
        let t1 = Instant::now();
        let scene = super::scene_of(&sc.capture, cfg);
        let id = super::synth::case_name(i, posture);
        let case = sc
            .capture
            .truth
            .clone()
            .and_then(|truth| prepare_case(&id, &scene, truth, &single, 1.5).ok());
        (case, (t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64())
    });
    let t_prepared = t_all.elapsed().as_secs_f64();
    let render_cpu: f64 = done.iter().map(|d| d.1).sum();
    let prepare_cpu: f64 = done.iter().map(|d| d.2).sum();
    let cases: Vec<Case> = done.into_iter().filter_map(|d| d.0).collect();
    let t_eval = Instant::now();
    let report = evaluate(&cases, &opts, SideSolver::for_mode(opts.mode));
    let eval_s = t_eval.elapsed().as_secs_f64();
    let total = t_all.elapsed().as_secs_f64();
    println!(
        "subjects     {} ({} captures, {} usable), mode {}, {} worker(s), colour {}",
        args.subjects,
        jobs.len(),
        cases.len(),
        opts.mode.name(),
        workers,
        if args.with_color {
            "rendered"
        } else {
            "skipped"
        }
    );
    println!(
        "render       {render_cpu:.1} s CPU ({:.0} ms per capture)",
        render_cpu * 1e3 / jobs.len().max(1) as f64
    );
    println!(
        "prepare      {prepare_cpu:.1} s CPU ({:.0} ms per capture)",
        prepare_cpu * 1e3 / jobs.len().max(1) as f64
    );
    println!("synth+prepare {t_prepared:.1} s wall");
    println!(
        "fit + LOO    {eval_s:.2} s wall ({} folds)",
        report.folds.len()
    );
    println!(
        "total        {total:.1} s wall; goal {GOAL_S:.0} s: {:.2}× the goal{}",
        total / GOAL_S,
        if total <= GOAL_S {
            " (met)"
        } else {
            " (NOT met)"
        }
    );
    if let Some(m) = super::bench::peak_rss_mib() {
        println!("peak RSS     {m:.0} MiB");
    }
    println!(
        "result       {:.2} ± {:.2} mm, {:.2} ± {:.2}° over {} targets",
        report.overall.position_mm.mean,
        report.overall.position_mm.sd,
        report.overall.orientation_deg.mean,
        report.overall.orientation_deg.sd,
        report.overall.cases
    );
    Ok(0)
}
