//! The binary's command line: [`args`] (what is parsed) and [`commands`] (what each subcommand
//! runs).

pub(crate) mod args;
pub(crate) mod commands;

pub(crate) use args::{Cli, Cmd};
