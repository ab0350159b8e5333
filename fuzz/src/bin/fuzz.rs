//! One AFL binary for every target: `fuzz TARGET` (see fuzz/README.md and `make fuzz`).

#[path = "../targets.rs"]
mod targets;

fn main() {
    let name = std::env::args().nth(1).unwrap_or_default();
    let Some(f) = targets::target(&name) else {
        let names: Vec<&str> = targets::TARGETS.iter().map(|(n, _)| *n).collect();
        eprintln!("usage: fuzz TARGET, one of {}", names.join(", "));
        std::process::exit(2);
    };
    // Before the fork server starts: one scratch folder for every run of this instance.
    targets::scratch();
    afl::fuzz!(|data: &[u8]| {
        f(data);
    });
}
