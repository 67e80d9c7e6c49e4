//! A progress bar on stderr for long runs (only when stderr is a terminal;
//! logs and pipes stay clean).

use std::io::{IsTerminal, Write};
use std::time::Instant;

pub struct Progress {
    label: String,
    total: usize,
    done: usize,
    start: Instant,
    tty: bool,
}

impl Progress {
    pub fn new(label: &str, total: usize) -> Self {
        let p = Self {
            label: label.to_owned(),
            total,
            done: 0,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
        };
        p.draw();
        p
    }

    pub fn tick(&mut self) {
        self.done += 1;
        self.draw();
    }

    fn draw(&self) {
        if !self.tty {
            return;
        }
        let width = 30;
        let frac = if self.total == 0 {
            1.0
        } else {
            self.done as f64 / self.total as f64
        };
        let filled = (frac * f64::from(width)).round() as usize;
        let elapsed = self.start.elapsed().as_secs_f64();
        let eta = if self.done > 0 {
            elapsed / self.done as f64 * (self.total - self.done) as f64
        } else {
            0.0
        };
        let mut e = std::io::stderr();
        let _ = write!(
            e,
            "\r{} [{}{}] {}/{} {:.0}s elapsed, {:.0}s left ",
            self.label,
            "#".repeat(filled),
            " ".repeat(width as usize - filled.min(width as usize)),
            self.done,
            self.total,
            elapsed,
            eta
        );
        if self.done >= self.total {
            let _ = writeln!(e);
        }
        let _ = e.flush();
    }
}
