//! What the binaries print when they fail: the error and those of its causes that add something.
//! anyhow's `{:?}` repeats a cause that the message above it already quotes (tonic, io and our
//! own errors often do), and prints a backtrace when RUST_BACKTRACE is set; a person at the
//! microscope PC needs one readable paragraph.

use std::error::Error;

/// `e`'s message, then each cause whose text the lines before do not already contain, one per
/// line, indented.
pub fn describe(e: &(dyn Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !text.trim().is_empty() && !out.contains(&text) {
            out.push_str("\n  caused by: ");
            out.push_str(&text);
        }
        cause = c.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{msg}")]
    struct E {
        msg: &'static str,
        #[source]
        inner: Option<Box<E>>,
    }

    fn chain(msgs: &[&'static str]) -> E {
        msgs.iter()
            .rev()
            .fold(None, |inner, &msg| {
                Some(E {
                    msg,
                    inner: inner.map(Box::new),
                })
            })
            .unwrap()
    }

    #[test]
    fn causes_already_quoted_are_not_repeated() {
        let e = chain(&[
            "cannot bind 127.0.0.1:1: address in use",
            "address in use",
            "transport error",
            "address in use",
        ]);
        assert_eq!(
            describe(&e),
            "cannot bind 127.0.0.1:1: address in use\n  caused by: transport error"
        );
    }

    #[test]
    fn an_error_without_causes_is_its_message() {
        assert_eq!(describe(&chain(&["no learner"])), "no learner");
    }
}
