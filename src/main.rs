//! The `vla-attc` binary: parses the command line (with `serve --config FILE` merged in) and hands over to [`vla_attc::cli::run`].

fn main() -> anyhow::Result<()> {
    vla_attc::cli::run(vla_attc::cli::Cli::parse_args())
}
