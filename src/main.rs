//! The `vla-attc` binary: parses the command line and hands over to [`vla_attc::cli::run`].

use clap::Parser;

fn main() -> anyhow::Result<()> {
    vla_attc::cli::run(vla_attc::cli::Cli::parse())
}
