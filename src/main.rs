//! `tap`: the one command-line entry point of the system. Each subcommand parses its arguments,
//! sets up logging and a tokio runtime, and calls into the role crates; no role logic lives here.

mod cli;
mod config;
mod heap;
mod png;
mod spec;

#[global_allocator]
static ALLOCATOR: heap::CountingAllocator = heap::CountingAllocator;

use clap::Parser;

fn main() -> std::process::ExitCode {
    heap::keep_freed_memory();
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
