//! Progress for long commands: an indicatif bar when stderr is a terminal, otherwise a plain line
//! at every 10 % so logs and CI show progress too.

use std::io::IsTerminal;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

/// A progress report over `total` units.
pub struct Progress {
    bar: Option<ProgressBar>,
    label: String,
    total: u64,
    next_line: u64,
    started: Instant,
}

impl Progress {
    /// Starts reporting `label` over `total` units of `unit`.
    pub fn new(label: &str, total: u64, unit: &str) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            let template = format!(
                "{{msg}} [{{bar:40}}] {{human_pos}}/{{human_len}} {unit} ({{per_sec}}, eta {{eta}})"
            );
            bar.set_style(
                ProgressStyle::with_template(&template)
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            bar.set_message(label.to_owned());
            bar
        });
        Self { bar, label: label.to_owned(), total, next_line: 0, started: Instant::now() }
    }

    /// Reports that `done` units are finished.
    pub fn set(&mut self, done: u64) {
        match &self.bar {
            Some(bar) => bar.set_position(done),
            None => {
                if done >= self.next_line {
                    let pct = 100 * done / self.total.max(1);
                    eprintln!(
                        "{}: {done}/{} ({pct}%, {:.1} s)",
                        self.label,
                        self.total,
                        self.started.elapsed().as_secs_f64()
                    );
                    self.next_line = done + self.total.div_ceil(10);
                }
            }
        }
    }

    /// Ends the report.
    pub fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
        eprintln!("{}: done in {:.2} s", self.label, self.started.elapsed().as_secs_f64());
    }
}
