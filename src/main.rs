//! The `mesh2nerf` binary: the command line is [`cli`]; everything it runs is the library's.

mod cli;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    cli::run()
}
