//! `pleura synth`: write synthetic subjects as capture folders.

use std::path::PathBuf;

use anyhow::Context;
use pleura::config::PleuraConfig;
use pleura::synth::anatomy::{PopulationPreset, SynthPosture};
use pleura::synth::{render_subject, SynthConfig};

use super::progress::Progress;
use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Number of subjects (each written in both postures), 1 to 100 000.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub subjects: u64,
    /// Seed: subject i of seed S is the same whatever --subjects says.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (one capture folder per subject and posture).
    #[arg(long)]
    pub out: PathBuf,
    /// The population: `general` (both sexes, 1.55–1.95 m) or `paper`
    /// (the paper's: men, 168–187 cm, 50–130 kg). Default: the
    /// configuration's `[synth.population]` (general unless changed).
    #[arg(long)]
    pub population: Option<PopulationPreset>,
    /// First subject index (to extend a set), at most 1 000 000.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1_000_000))]
    pub first: u64,
}

/// Folder name of a subject's capture.
pub fn case_name(index: u64, posture: SynthPosture) -> String {
    let p = match posture {
        SynthPosture::Front => "front",
        SynthPosture::Side => "side",
    };
    format!("s{index:03}-{p}")
}

pub fn write_one(
    cfg: &SynthConfig,
    seed: u64,
    index: u64,
    posture: SynthPosture,
    dir: &std::path::Path,
) -> anyhow::Result<()> {
    let sc = render_subject(cfg, seed, index, posture);
    pleura_camera::write_capture(dir, &sc.capture)?;
    for (key, kp) in &sc.keypoint_sets {
        pleura_camera::write_keypoints_named(dir, key, kp)?;
    }
    Ok(())
}

pub fn run(args: &Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    if args.subjects == 0 {
        return Err(Failure::config(anyhow::anyhow!(
            "--subjects must be at least 1"
        )));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))
        .map_err(Failure::other)?;
    let mut synth = cfg.synth.clone();
    if let Some(p) = args.population {
        synth.population = p.population();
    }
    let manifest = serde_json::json!({
        "generator": "pleura synth",
        "version": env!("CARGO_PKG_VERSION"),
        "seed": args.seed,
        "subjects": [args.first, args.first + args.subjects],
        "population": args.population,
        "config": synth,
    });
    std::fs::write(
        args.out.join("synth.json"),
        serde_json::to_string_pretty(&manifest).map_err(Failure::other)? + "\n",
    )
    .map_err(Failure::other)?;
    let synth_cfg = synth.resolved();
    let t0 = std::time::Instant::now();
    let mut bar = Progress::new("synth", (args.subjects * 2) as usize);
    for i in args.first..args.first + args.subjects {
        for posture in [SynthPosture::Front, SynthPosture::Side] {
            let dir = args.out.join(case_name(i, posture));
            write_one(&synth_cfg, args.seed, i, posture, &dir)
                .with_context(|| format!("writing {}", dir.display()))
                .map_err(Failure::other)?;
            bar.tick();
        }
    }
    println!(
        "wrote {} subjects × 2 postures to {} in {:.1} s",
        args.subjects,
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(0)
}
