//! The `sqdm-client` binary: simulated SQDM scans against the learner, sweeps, a load test, the
//! paper's reproduction. Arguments and printing only: the work is in the library.
// `!(x > 0.0)` rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod cli;

use clap::Parser;

use cli::commands::{family, load, reproduce, scan, sweep};
use cli::{Cli, Cmd};

#[tokio::main]
async fn main() -> std::process::ExitCode {
    match run().await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", sqdm_learner::cli::describe(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Scan(a) => scan(a).await,
        Cmd::Sweep(a) => sweep(a).await,
        Cmd::Load(a) => load(a).await,
        Cmd::Reproduce(a) => reproduce(a).await,
        Cmd::Family(a) => family(a).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqdm_client::learner::KernelForm;
    use sqdm_client::plant::Dip;
    use sqdm_client::source::Source;
    use sqdm_client::surface::SurfaceKind;

    fn parse(args: &[&str]) -> Cmd {
        Cli::try_parse_from(std::iter::once("sqdm-client").chain(args.iter().copied()))
            .unwrap_or_else(|e| panic!("{args:?}: {e}"))
            .cmd
    }

    #[test]
    fn the_spellings_readme_and_the_scripts_use_still_parse() {
        let Cmd::Scan(a) = parse(&["scan", "--ff", "fitc", "--surface", "r1", "--dip", "plus"])
        else {
            panic!("not a scan")
        };
        assert_eq!(
            (a.ff, a.surface, a.dip),
            (Source::FITC, SurfaceKind::R1, Dip::Plus)
        );
        for (spelling, dip) in [
            ("minus", Dip::Minus),
            ("v-", Dip::Minus),
            ("V-", Dip::Minus),
            ("vminus", Dip::Minus),
            ("v+", Dip::Plus),
            ("V+", Dip::Plus),
            ("vplus", Dip::Plus),
        ] {
            let Cmd::Scan(a) = parse(&["scan", "--dip", spelling, "--ff", "sod-sw"]) else {
                panic!("not a scan")
            };
            assert_eq!((a.dip, a.ff), (dip, Source::SOD_SW), "{spelling}");
        }
        let Cmd::Sweep(a) = parse(&[
            "sweep",
            "--methods",
            "none,previous,linear,fitc,sod-evolving",
            "--surfaces",
            "r1,r2,random",
            "--kernel",
            "iso",
        ]) else {
            panic!("not a sweep")
        };
        assert_eq!(a.methods.len(), 5);
        assert_eq!(
            a.surfaces,
            [SurfaceKind::R1, SurfaceKind::R2, SurfaceKind::Random]
        );
        assert_eq!(a.dips, [Dip::Plus, Dip::Minus]);
        assert_eq!(a.common.kernel, Some(KernelForm::Isotropic));
        let Cmd::Reproduce(a) = parse(&["reproduce", "--only", "r2", "--merge"]) else {
            panic!("not reproduce")
        };
        assert_eq!(a.only, [SurfaceKind::R2]);
        let Cmd::Load(a) = parse(&["load", "--method", "ssgpr"]) else {
            panic!("not load")
        };
        assert_eq!(a.method, Source::SSGPR);
        let Cmd::Family(a) = parse(&[
            "family",
            "--seeds",
            "201-203",
            "--sources",
            "previous,robust,oracle",
            "--dips",
            "v+",
        ]) else {
            panic!("not family")
        };
        assert_eq!(a.seeds.0, [201, 202, 203]);
        assert_eq!(
            a.sources,
            [Source::PREVIOUS, Source::ROBUST, Source::ORACLE]
        );
        assert_eq!(a.dips, [Dip::Plus]);
        assert_eq!(a.surfaces, [SurfaceKind::Random]);
    }

    #[test]
    fn the_main_command_scans_with_the_best_source_and_recovers_lost_lines() {
        let Cmd::Scan(a) = parse(&["scan"]) else {
            panic!("not a scan")
        };
        assert_eq!(a.ff, Source::ROBUST_PIXEL);
        assert_eq!((a.speed.rescans, a.speed.adaptive), (3, false));
        // The paper's method stays one flag away, and so does a scan that loses the image.
        let Cmd::Scan(a) = parse(&["scan", "--ff", "fitc", "--rescans", "0"]) else {
            panic!("not a scan")
        };
        assert_eq!((a.ff, a.speed.rescans), (Source::FITC, 0));
    }

    #[test]
    fn a_misspelt_choice_is_refused_with_the_choices() {
        for args in [
            &["scan", "--ff", "fitcc"][..],
            &["scan", "--dip", "up"],
            &["scan", "--surface", "r3"],
            &["sweep", "--kernel", "rbf"],
        ] {
            let e = Cli::try_parse_from(std::iter::once("sqdm-client").chain(args.iter().copied()))
                .err()
                .unwrap_or_else(|| panic!("{args:?} parsed"))
                .to_string();
            assert!(e.contains("possible values"), "{args:?}: {e}");
        }
    }
}
