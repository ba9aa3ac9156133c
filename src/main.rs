//! `tap`: the one command-line entry point of the system. Each subcommand parses its arguments,
//! sets up logging and a tokio runtime, and calls into the role crates (`tap-run` for the run's
//! wiring, `tap-analysis` for plots, comparisons, renders and benchmarks); no role logic lives
//! here.

mod cli;

/// A benchmark build (`--features bench-alloc`) counts the heap's live bytes, which `tap bench
/// env` reports per environment; other builds use the system allocator as it is.
#[cfg(feature = "bench-alloc")]
#[global_allocator]
static ALLOCATOR: tap_analysis::heap::CountingAllocator = tap_analysis::heap::CountingAllocator;

use clap::Parser;

fn main() -> std::process::ExitCode {
    tap_run::process::keep_freed_memory();
    let args = cli::Cli::parse();
    cli::init_tracing(args.verbose);
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
