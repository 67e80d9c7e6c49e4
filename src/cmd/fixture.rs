//! `pleura make-fixture`: the project's own synthetic capture.

use std::path::PathBuf;

use super::Failure;

#[derive(clap::Args)]
pub struct Args {
    /// Output capture folder.
    #[arg(long, default_value = "sim-fixtures/torso-01")]
    pub out: PathBuf,
}

pub fn run(args: &Args) -> Result<u8, Failure> {
    let capture = pleura::synth_simple::render(&pleura::synth_simple::TorsoSpec::default());
    pleura_camera::write_capture(&args.out, &capture).map_err(Failure::other)?;
    println!("wrote {}", args.out.display());
    Ok(0)
}
