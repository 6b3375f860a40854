//! Progress bars that degrade to plain lines without a terminal.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` steps with `template` (indicatif syntax), or the default style if the
/// template does not parse.
pub fn bar(len: u64, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Prints `line` above the bar, or on stderr when the bar is hidden (no terminal, as in CI
/// logs), so that no line is lost.
pub fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        // A failed write to stderr has nowhere to be reported; it must not panic.
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), "{line}");
    } else {
        bar.println(line);
    }
}
