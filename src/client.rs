//! Farm commands of the command line: submit a scene to a server, poll it, fetch results.

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum FarmCommand {}

pub fn run(cmd: FarmCommand) -> Result<()> {
    match cmd {}
}
