//! The progress bar every long-running command shows (hidden when not wanted).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` steps labelled `label`; `extra` is appended to the template (e.g.
/// `" {msg}"`). Hidden when `visible` is false.
pub fn progress_bar(len: u64, label: &str, extra: &str, visible: bool) -> ProgressBar {
    let bar = if visible { ProgressBar::new(len) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template(&format!("{label} [{{bar:30}}] {{pos}}/{{len}} {{per_sec}} eta {{eta}}{extra}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}
