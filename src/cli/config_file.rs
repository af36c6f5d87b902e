//! `serve --config FILE`: a TOML file whose keys are `serve`'s flag names, merged under the
//! command line and the `VLA_ATTC_*` variables.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use super::Cli;

impl Cli {
    /// Parses the process's arguments, with `serve --config FILE` merged in (see
    /// [`Cli::try_parse_with_config`]); exits with clap's message on an error.
    pub fn parse_args() -> Cli {
        match Cli::try_parse_with_config(std::env::args_os().collect()) {
            Ok(cli) => cli,
            Err(e) => {
                if let Some(clap) = e.downcast_ref::<clap::Error>() {
                    clap.exit();
                }
                eprintln!("error: {e:#}");
                std::process::exit(2);
            }
        }
    }

    /// Parses `args`; for `serve --config FILE`, every key of the TOML file that is not
    /// already set on the command line or through its `VLA_ATTC_*` variable is added as
    /// that flag. Unknown keys and values of the wrong type are errors naming the key.
    pub fn try_parse_with_config(args: Vec<std::ffi::OsString>) -> anyhow::Result<Cli> {
        use clap::parser::ValueSource;
        use clap::{CommandFactory, FromArgMatches};

        let matches = Cli::command().try_get_matches_from(args.clone())?;
        let Some(("serve", serve)) = matches.subcommand() else {
            return Ok(Cli::from_arg_matches(&matches)?);
        };
        let Some(file) = serve.get_one::<PathBuf>("config") else {
            return Ok(Cli::from_arg_matches(&matches)?);
        };
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("cannot read --config {}", file.display()))?;
        let table: toml::Table = toml::from_str(&text)
            .with_context(|| format!("--config {}: not valid TOML", file.display()))?;
        let command = Cli::command();
        let serve_cmd = command
            .find_subcommand("serve")
            .context("no serve subcommand")?;
        let mut extra: Vec<std::ffi::OsString> = Vec::new();
        for (key, value) in &table {
            let id = key.replace('-', "_");
            let known = serve_cmd
                .get_arguments()
                .any(|a| a.get_id().as_str() == id && a.get_long().is_some());
            if !known || id == "config" {
                anyhow::bail!(
                    "--config {}: unknown key `{key}` (keys are serve's flag names)",
                    file.display()
                );
            }
            if matches!(
                serve.value_source(&id),
                Some(ValueSource::CommandLine | ValueSource::EnvVariable)
            ) {
                continue;
            }
            let flag = format!("--{}", id.replace('_', "-"));
            let text = match value {
                toml::Value::String(v) => v.clone(),
                toml::Value::Integer(v) => v.to_string(),
                toml::Value::Float(v) => v.to_string(),
                toml::Value::Boolean(true) => {
                    extra.push(flag.into());
                    continue;
                }
                toml::Value::Boolean(false) => continue,
                _ => anyhow::bail!(
                    "--config {}: key `{key}` must be a string, number or boolean",
                    file.display()
                ),
            };
            extra.push(format!("{flag}={text}").into());
        }
        // `serve` is the last subcommand, so its flags can follow the given ones.
        let mut all = args;
        all.extend(extra);
        Cli::try_parse_from(all).with_context(|| format!("in --config {}", file.display()))
    }
}
