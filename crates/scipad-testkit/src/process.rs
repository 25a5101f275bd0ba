//! What the integration tests read from a finished process.

use std::process::Output;

/// stdout then stderr, as one text (what an assertion message should show).
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// [`text`], after asserting that the process succeeded (its text is the message if not).
pub fn ok(o: &Output) -> String {
    let t = text(o);
    assert!(o.status.success(), "{t}");
    t
}
