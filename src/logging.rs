//! Where the libraries' log events go: stderr, filtered by `HDMI_LOG` (an `EnvFilter`
//! directive such as `debug` or `hdmi_coordinator=debug,zenoh=info`; by default hdmi's own events
//! from `info` up and other crates' from `warn` up), as human lines, or as JSON lines with
//! `HDMI_LOG_FORMAT=json` (for log collectors on a cluster).

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// hdmi's crates at `info`, everything else (zenoh, tonic) at `warn`.
const DEFAULT_FILTER: &str =
    "warn,hdmi=info,hdmi_shared=info,hdmi_sim=info,hdmi_workers=info,hdmi_coordinator=info";

/// Installs the subscriber for this process. A bad `HDMI_LOG` is reported and the default used:
/// logging never stops a command.
pub fn init() {
    let filter = match std::env::var("HDMI_LOG") {
        Ok(directive) if !directive.is_empty() => {
            EnvFilter::try_new(&directive).unwrap_or_else(|e| {
                eprintln!(
                    "warning: HDMI_LOG={directive:?} is not a log filter ({e}); using the default"
                );
                EnvFilter::new(DEFAULT_FILTER)
            })
        }
        _ => EnvFilter::new(DEFAULT_FILTER),
    };
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let installed = match std::env::var("HDMI_LOG_FORMAT").as_deref() {
        Ok("json") => builder.json().try_init(),
        _ => builder.with_ansi(std::io::stderr().is_terminal()).try_init(),
    };
    if let Err(e) = installed {
        eprintln!("warning: no log subscriber: {e}");
    }
}
