//! Progress for long commands: an indicatif bar when stderr is a terminal, otherwise a plain line
//! at every 10 % and at least once a minute (see [`LinePacer`]), so logs and CI show progress too.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// The longest a running report stays silent when it prints lines instead of a bar.
pub const MAX_SILENCE: Duration = Duration::from_secs(60);

/// When a line-printing progress report prints: at its first report, at every further tenth of
/// the total, and otherwise once [`MAX_SILENCE`] has passed with progress made since the last line.
/// (A 20,000-update training task at 3 updates/s would print only every 11 minutes by tenths.)
#[derive(Debug, Default)]
pub struct LinePacer {
    last: Option<Printed>,
}

#[derive(Debug)]
struct Printed {
    tenth: u64,
    done: f64,
    at: Instant,
}

impl LinePacer {
    /// Whether the report of `done` out of `total` at `now` gets a line; if so, records it.
    pub fn due(&mut self, done: f64, total: f64, now: Instant) -> bool {
        let tenth = if total > 0.0 { (10.0 * done / total).floor().max(0.0) as u64 } else { 0 };
        let due = match &self.last {
            None => true,
            Some(last) => {
                tenth > last.tenth
                    || (done > last.done && now.duration_since(last.at) >= MAX_SILENCE)
            }
        };
        if due {
            self.last = Some(Printed { tenth, done, at: now });
        }
        due
    }
}

/// `done` out of `total` in whole percent, 0 for an empty total.
pub fn percent(done: f64, total: f64) -> u64 {
    if total > 0.0 { (100.0 * done / total).floor().clamp(0.0, 100.0) as u64 } else { 0 }
}

/// A progress report over `total` units.
pub struct Progress {
    bar: Option<ProgressBar>,
    label: String,
    total: u64,
    pacer: LinePacer,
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
        Self {
            bar,
            label: label.to_owned(),
            total,
            pacer: LinePacer::default(),
            started: Instant::now(),
        }
    }

    /// Reports that `done` units are finished.
    pub fn set(&mut self, done: u64) {
        match &self.bar {
            Some(bar) => bar.set_position(done),
            None => {
                let (done_f, total_f) = (done as f64, self.total as f64);
                if self.pacer.due(done_f, total_f, Instant::now()) {
                    eprintln!(
                        "{}: {done}/{} ({}%, {:.1} s)",
                        self.label,
                        self.total,
                        percent(done_f, total_f),
                        self.started.elapsed().as_secs_f64()
                    );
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_at_the_first_report_and_at_each_new_tenth() {
        let mut pacer = LinePacer::default();
        let t0 = Instant::now();
        assert!(pacer.due(0.0, 1000.0, t0));
        assert!(!pacer.due(50.0, 1000.0, t0));
        assert!(!pacer.due(99.0, 1000.0, t0));
        assert!(pacer.due(100.0, 1000.0, t0));
        assert!(!pacer.due(150.0, 1000.0, t0));
        // Skipping tenths prints once, at the tenth reached.
        assert!(pacer.due(420.0, 1000.0, t0));
        assert!(!pacer.due(450.0, 1000.0, t0));
        assert!(pacer.due(1000.0, 1000.0, t0));
    }

    #[test]
    fn a_slow_report_gets_a_line_each_minute_it_moves() {
        let mut pacer = LinePacer::default();
        let t0 = Instant::now();
        assert!(pacer.due(1.0, 20_000.0, t0));
        assert!(!pacer.due(100.0, 20_000.0, t0 + MAX_SILENCE - Duration::from_secs(1)));
        assert!(pacer.due(180.0, 20_000.0, t0 + MAX_SILENCE));
        // The minute counts from the last line, not from the start.
        assert!(!pacer.due(200.0, 20_000.0, t0 + MAX_SILENCE + Duration::from_secs(30)));
        assert!(pacer.due(360.0, 20_000.0, t0 + 2 * MAX_SILENCE));
        // A report that has not moved stays silent however long it waits.
        assert!(!pacer.due(360.0, 20_000.0, t0 + 10 * MAX_SILENCE));
    }

    #[test]
    fn an_empty_total_prints_its_first_report_only() {
        let mut pacer = LinePacer::default();
        let t0 = Instant::now();
        assert!(pacer.due(0.0, 0.0, t0));
        assert!(!pacer.due(0.0, 0.0, t0 + 2 * MAX_SILENCE));
        assert_eq!(percent(3.0, 0.0), 0);
        assert_eq!(percent(1.0, 3.0), 33);
        assert_eq!(percent(5.0, 4.0), 100);
    }
}
