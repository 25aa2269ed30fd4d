//! Text that a client or the scanner chose (a client name, an MRD config
//! file name) on its way into a log line. Escaped, so it cannot forge log
//! lines or send terminal escapes, and cut short, so it cannot flood the
//! journal.

/// The most characters of such text a log line shows.
pub const LOGGED_CHARS: usize = 64;

/// `text` as a log line may show it: control characters, quotes and
/// backslashes escaped as in Rust's `{:?}`, at most [`LOGGED_CHARS`]
/// characters of the original, with `…` when cut.
pub fn loggable(text: &str) -> String {
    let mut shown: String = text
        .chars()
        .take(LOGGED_CHARS)
        .flat_map(char::escape_debug)
        .collect();
    if text.chars().nth(LOGGED_CHARS).is_some() {
        shown.push('…');
    }
    shown
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forged_lines_and_escapes_stay_on_one_line() {
        assert_eq!(loggable("e3pose-sim 0.1"), "e3pose-sim 0.1");
        let forged = "bridge\n2026-12-20T07:00:00Z  INFO e3pose: shutdown requested\x1b[2J";
        let shown = loggable(forged);
        assert!(!shown.contains('\n') && !shown.contains('\x1b'), "{shown}");
        assert!(shown.starts_with("bridge\\n2026"), "{shown}");
        let long = "x".repeat(10_000);
        let shown = loggable(&long);
        assert_eq!(shown.chars().count(), LOGGED_CHARS + 1);
        assert!(shown.ends_with('…'));
        assert_eq!(
            loggable(&"é".repeat(LOGGED_CHARS)),
            "é".repeat(LOGGED_CHARS)
        );
        assert_eq!(loggable(""), "");
    }
}
