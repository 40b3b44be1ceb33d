//! Progress on long work, wherever stderr goes.
//!
//! On a terminal, an indicatif bar (or spinner) on stderr. When stderr is not a terminal (CI,
//! a log file, `nohup`), indicatif draws nothing, so a ticker thread prints one plain line
//! every [`LINE_INTERVAL`] instead, `what: done/total (percent), rate, time left`, and one
//! closing line when the work took longer than that: a log of a long `train` or `critical` run
//! shows that it moves and when it will end. Libraries only report counts (callbacks); the
//! rendering is here, once, for every command ([`BatchBar`] follows one batch's WatchBatch
//! events).

use std::io::Write;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use drfsearch_proto::v1 as pb;
use indicatif::{ProgressBar, ProgressStyle};

/// How often a line is printed when stderr is not a terminal.
pub const LINE_INTERVAL: Duration = Duration::from_secs(10);

/// Where the lines go (stderr, or a buffer in tests).
type Sink = Arc<Mutex<dyn Write + Send>>;

/// A progress bar that also reports as plain lines when it cannot draw (see the module doc).
/// Dereferences to the indicatif bar for everything else (`inc`, `set_message`, ...).
#[derive(Debug)]
pub struct Progress {
    bar: ProgressBar,
    ticker: Option<Ticker>,
}

#[derive(Debug)]
struct Ticker {
    /// Dropping it stops the thread.
    stop: Option<mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::ops::Deref for Progress {
    type Target = ProgressBar;

    fn deref(&self) -> &ProgressBar {
        &self.bar
    }
}

impl Progress {
    /// A bar for `len` steps of `what`.
    pub fn bar(len: u64, what: &str) -> Progress {
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} {prefix} {msg:<12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        Self::start(bar, what, Duration::from_millis(200))
    }

    /// A spinner for work of unknown length.
    pub fn spinner(what: &str) -> Progress {
        let bar = ProgressBar::new_spinner();
        bar.set_style(
            ProgressStyle::with_template("{spinner} {prefix} {msg} ({elapsed})")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        Self::start(bar, what, Duration::from_millis(120))
    }

    fn start(bar: ProgressBar, what: &str, tick: Duration) -> Progress {
        bar.set_prefix(what.to_string());
        bar.enable_steady_tick(tick);
        let ticker = bar.is_hidden().then(|| {
            let stderr: Sink = Arc::new(Mutex::new(std::io::stderr()));
            Ticker::start(bar.clone(), what.to_string(), LINE_INTERVAL, stderr)
        });
        Progress { bar, ticker }
    }

    /// A bar that reports as lines to `sink` every `interval`, whatever stderr is.
    #[cfg(test)]
    fn lines(len: u64, what: &str, interval: Duration, sink: Sink) -> Progress {
        let bar = ProgressBar::hidden();
        bar.set_length(len);
        let ticker = Some(Ticker::start(bar.clone(), what.to_string(), interval, sink));
        Progress { bar, ticker }
    }

    /// Prints `line` above the bar, or as a plain line when there is no bar.
    pub fn println(&self, line: impl AsRef<str>) {
        if self.bar.is_hidden() {
            eprintln!("{}", line.as_ref());
        } else {
            self.bar.println(line);
        }
    }

    /// Clears the bar (and, without one, prints the closing line of long work).
    pub fn finish_and_clear(mut self) {
        self.bar.finish_and_clear();
        if let Some(mut t) = self.ticker.take() {
            t.stop();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(mut t) = self.ticker.take() {
            t.stop();
        }
    }
}

impl Ticker {
    fn start(bar: ProgressBar, what: String, interval: Duration, sink: Sink) -> Ticker {
        let (stop, stopped) = mpsc::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || {
                let mut printed = false;
                let write = |line: String| {
                    if let Ok(mut s) = sink.lock() {
                        let _ = writeln!(s, "{line}");
                    }
                };
                loop {
                    match stopped.recv_timeout(interval) {
                        Err(RecvTimeoutError::Timeout) => {
                            write(status_line(&what, &bar, false));
                            printed = true;
                        }
                        // Stopped: a closing line when there were others before it.
                        Ok(()) | Err(RecvTimeoutError::Disconnected) => {
                            if printed {
                                write(status_line(&what, &bar, true));
                            }
                            return;
                        }
                    }
                }
            })
            .ok();
        Ticker {
            stop: Some(stop),
            thread,
        }
    }

    fn stop(&mut self) {
        self.stop.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `what: 120/300 (40 %), 3.2/s, 56 s left, msg` (or `what: 300/300 in 61.2 s` at the end).
fn status_line(what: &str, bar: &ProgressBar, done: bool) -> String {
    let pos = bar.position();
    let elapsed = bar.elapsed().as_secs_f64();
    let msg = bar.message();
    let tail = if msg.is_empty() {
        String::new()
    } else {
        format!(", {msg}")
    };
    let rate = if elapsed > 0.0 {
        pos as f64 / elapsed
    } else {
        0.0
    };
    match bar.length().filter(|&l| l > 0) {
        Some(len) if done => format!("{what}: {pos}/{len} in {elapsed:.1} s ({rate:.2}/s){tail}"),
        Some(len) => {
            let left = if rate > 0.0 {
                format!("{:.0} s left", len.saturating_sub(pos) as f64 / rate)
            } else {
                "time left unknown".to_string()
            };
            format!(
                "{what}: {pos}/{len} ({:.0} %), {rate:.2}/s, {left}{tail}",
                100.0 * pos as f64 / len as f64
            )
        }
        None if done => format!("{what}: done in {elapsed:.1} s{tail}"),
        None => format!("{what}: {elapsed:.0} s so far{tail}"),
    }
}

/// A progress bar following one batch's WatchBatch events: the combinations done, a line per
/// finished scene, and the batch's status when it ends.
pub struct BatchBar {
    bar: Progress,
    last: Option<pb::BatchSummary>,
}

impl Default for BatchBar {
    fn default() -> Self {
        Self::new()
    }
}

impl BatchBar {
    pub fn new() -> BatchBar {
        BatchBar {
            bar: Progress::bar(0, "unrolls"),
            last: None,
        }
    }

    pub fn update(&mut self, ev: &pb::BatchEvent) {
        if let Some(b) = &ev.batch {
            let p = b.progress.unwrap_or_default();
            self.bar.set_length(p.total_combinations);
            self.bar.set_position(p.done_combinations);
            self.bar.set_message(format!(
                "{:?} {}/{} scenes",
                b.status(),
                p.complete_scenes,
                p.total_scenes
            ));
            self.last = Some(b.clone());
        }
        for s in &ev.scenes_finished {
            self.bar.println(format!(
                "scene {} (position {}): {:?}{}",
                s.scene_id,
                s.position,
                s.status(),
                s.critical
                    .as_ref()
                    .map(|c| format!(", critical combination {} (J = {:.2})", c.index, c.cost))
                    .unwrap_or_default()
            ));
        }
    }

    /// Clears the bar and prints the batch's status; its last summary, if any event came.
    pub fn finish(self) -> Option<pb::BatchSummary> {
        self.bar.finish_and_clear();
        let b = self.last?;
        eprintln!(
            "batch {} {:?}{}",
            b.batch_id,
            b.status(),
            if b.error.is_empty() {
                String::new()
            } else {
                format!(": {}", crate::common::printable(&b.error))
            }
        );
        Some(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);

    impl Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().expect("lock").extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    /// Without a terminal, long work reports done/total, rate and time left every interval,
    /// and one closing line.
    #[test]
    fn lines_report_done_total_rate_and_time_left() {
        let buf = Buffer::default();
        let sink: Sink = Arc::new(Mutex::new(buf.clone()));
        let p = Progress::lines(10, "windows", Duration::from_millis(40), sink);
        p.inc(4);
        p.set_message("loss 0.5");
        std::thread::sleep(Duration::from_millis(130));
        p.inc(6);
        p.finish_and_clear();
        let text = String::from_utf8(buf.0.lock().expect("lock").clone()).expect("utf-8");
        let lines: Vec<&str> = text.lines().collect();
        assert!(lines.len() >= 3, "{text}");
        assert!(
            lines[0].starts_with("windows: 4/10 (40 %), ")
                && lines[0].contains("/s, ")
                && lines[0].contains(" s left, loss 0.5"),
            "{text}"
        );
        let last = lines.last().expect("closing line");
        assert!(last.starts_with("windows: 10/10 in "), "{text}");
    }

    /// Work shorter than the interval prints nothing at all.
    #[test]
    fn short_work_prints_nothing() {
        let buf = Buffer::default();
        let sink: Sink = Arc::new(Mutex::new(buf.clone()));
        let p = Progress::lines(3, "windows", Duration::from_secs(60), sink);
        p.inc(3);
        p.finish_and_clear();
        assert!(buf.0.lock().expect("lock").is_empty());
    }
}
