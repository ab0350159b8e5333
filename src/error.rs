//! Error chains on one line: every library error names its own problem and keeps its cause as
//! `source`, so an error and its causes read "a: b: c" without any part said twice.

/// `e` and each of its causes, joined by ": ".
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !text.is_empty() {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod tests {
    #[derive(Debug, thiserror::Error)]
    #[error("reading {0}")]
    struct Outer(&'static str, #[source] std::io::Error);

    #[test]
    fn causes_are_joined_once_each() {
        let e = Outer(
            "x.obj",
            std::io::Error::new(std::io::ErrorKind::NotFound, "No such file"),
        );
        assert_eq!(super::chain(&e), "reading x.obj: No such file");
    }
}
