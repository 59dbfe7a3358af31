//! The progress every long-running command shows: a bar on a terminal; where stderr is not
//! a terminal (a pod's log, a run piped to `tee` or a file) a log line at every tenth of
//! the way instead, so `kubectl logs` and a redirected run also say how far a long step
//! (embedding instructions, building view features, pre-training) has come.

use std::io::IsTerminal;
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

use indicatif::{HumanDuration, ProgressBar, ProgressStyle};

/// Prints a formatted line above a [`Progress`] bar or, where no bar is drawn, logs it at
/// INFO from the calling module, so a per-module `--log-level` filter selects it.
#[macro_export]
macro_rules! progress_println {
    ($bar:expr, $($arg:tt)+) => {{
        let bar: &$crate::progress::Progress = &$bar;
        if bar.shows_bar() {
            bar.println(format!($($arg)+));
        } else {
            $crate::__tracing::info!($($arg)+);
        }
    }};
}

/// A progress bar, or its log lines off a terminal. Hidden entirely when not wanted.
pub struct Progress {
    bar: ProgressBar,
    log: Option<Mutex<LogLines>>,
}

/// A bar of `len` steps labelled `label`; `extra` is appended to the bar's template (e.g.
/// `" {msg}"`). Nothing is shown when `visible` is false.
pub fn progress_bar(len: u64, label: &str, extra: &str, visible: bool) -> Progress {
    let on_terminal = visible && std::io::stderr().is_terminal();
    let bar = if on_terminal { ProgressBar::new(len) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template(&format!("{label} [{{bar:30}}] {{pos}}/{{len}} {{per_sec}} eta {{eta}}{extra}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let log = (visible && !on_terminal).then(|| Mutex::new(LogLines::new(label, len)));
    Progress { bar, log }
}

impl Progress {
    /// Advances by `n` steps.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.update(|l| l.pos + n);
    }

    /// Moves to step `pos`.
    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.update(|_| pos);
    }

    /// The message shown after the bar (and at the end of each log line).
    pub fn set_message(&self, message: impl Into<String>) {
        let message = message.into();
        if let Some(log) = &self.log {
            log.lock().unwrap_or_else(PoisonError::into_inner).message.clone_from(&message);
        }
        self.bar.set_message(message);
    }

    /// Whether a bar is drawn (on a terminal); otherwise lines are logged.
    pub fn shows_bar(&self) -> bool {
        !self.bar.is_hidden()
    }

    /// Prints a line above the bar (nothing where there is no bar: [`progress_println!`]
    /// logs it then, under the caller's module).
    pub fn println(&self, text: impl AsRef<str>) {
        self.bar.println(text.as_ref());
    }

    /// Removes the bar.
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
    }

    fn update(&self, pos: impl FnOnce(&LogLines) -> u64) {
        let Some(log) = &self.log else { return };
        let mut lines = log.lock().unwrap_or_else(PoisonError::into_inner);
        let pos = pos(&lines);
        if let Some(line) = lines.advance(pos, Instant::now()) {
            tracing::info!("{line}");
        }
    }
}

/// The log lines of a progress off a terminal: one each time another tenth is reached.
struct LogLines {
    label: String,
    len: u64,
    pos: u64,
    message: String,
    /// Tenths already logged.
    logged: u64,
    /// When and where the first position was seen (a resumed run starts part-way).
    start: Option<(Instant, u64)>,
}

impl LogLines {
    fn new(label: &str, len: u64) -> Self {
        Self { label: label.to_string(), len, pos: 0, message: String::new(), logged: 0, start: None }
    }

    /// Moves to `pos`; the line to log when it reaches a tenth not logged yet.
    fn advance(&mut self, pos: u64, now: Instant) -> Option<String> {
        self.pos = pos;
        let (t0, p0) = *self.start.get_or_insert((now, pos));
        let tenths = (pos.min(self.len) * 10).checked_div(self.len).unwrap_or(10);
        if tenths <= self.logged {
            return None;
        }
        self.logged = tenths;
        let elapsed = now.duration_since(t0).as_secs_f64();
        let done = pos.saturating_sub(p0);
        let mut line = format!("{}: {pos}/{} ({}%)", self.label, self.len, tenths * 10);
        if done > 0 && elapsed > 0.0 {
            let rate = done as f64 / elapsed;
            let eta = self.len.saturating_sub(pos) as f64 / rate;
            line.push_str(&format!(", {rate:.1}/s, eta {}", HumanDuration(std::time::Duration::from_secs_f64(eta))));
        }
        if !self.message.is_empty() {
            line.push_str(&format!(", {}", self.message));
        }
        Some(line)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// A log sink the test can read back.
    #[derive(Clone, Default)]
    struct Sink(std::sync::Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Sink {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap_or_else(PoisonError::into_inner).extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_line_without_a_bar_is_logged_from_the_calling_module() {
        let sink = Sink::default();
        let writer = sink.clone();
        let subscriber =
            tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).without_time().finish();
        tracing::subscriber::with_default(subscriber, || {
            let bar = progress_bar(10, "pretrain", "", false);
            assert!(!bar.shows_bar());
            crate::progress_println!(bar, "step {}: loss {:.1}", 3, 0.25);
        });
        let out = String::from_utf8(sink.0.lock().unwrap_or_else(PoisonError::into_inner).clone()).unwrap_or_default();
        assert!(out.contains("vlngpt_common::progress::tests: step 3: loss 0.2"), "{out}");
    }

    #[test]
    fn off_a_terminal_each_tenth_is_logged_once() {
        let mut l = LogLines::new("embedding instructions", 200);
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        assert_eq!(l.advance(0, at(0)), None, "the start is not a tenth");
        assert_eq!(l.advance(15, at(3)), None);
        assert_eq!(
            l.advance(20, at(4)).as_deref(),
            Some("embedding instructions: 20/200 (10%), 5.0/s, eta 36 seconds")
        );
        assert_eq!(l.advance(39, at(8)), None, "10 % is not logged twice");
        l.message = "loss 0.300".into();
        // a jump over several tenths logs once, at the furthest
        let line = l.advance(130, at(26)).expect("a line at 60 %");
        assert!(line.starts_with("embedding instructions: 130/200 (60%), 5.0/s"), "{line}");
        assert!(line.ends_with(", loss 0.300"), "{line}");
        assert!(l.advance(200, at(40)).expect("the end is logged").contains("(100%)"));
        assert_eq!(l.advance(200, at(41)), None);
    }

    #[test]
    fn a_resumed_progress_measures_its_rate_from_where_it_resumed() {
        let mut l = LogLines::new("pretrain", 100);
        let t0 = Instant::now();
        assert_eq!(l.advance(50, t0).as_deref(), Some("pretrain: 50/100 (50%)"));
        let line = l.advance(60, t0 + Duration::from_secs(10)).expect("60 %");
        assert!(line.contains("1.0/s"), "{line}");
    }

    #[test]
    fn an_empty_progress_is_done_at_once() {
        let mut l = LogLines::new("objects", 0);
        assert_eq!(l.advance(0, Instant::now()).as_deref(), Some("objects: 0/0 (100%)"));
    }
}
