//! The `sqdm-client` binary refuses bad input before it scans: a `--config` whose kernel name is
//! not a kernel form, and a misspelt source.

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sqdm-client"))
}

#[test]
fn a_config_with_a_bad_kernel_name_fails_naming_the_field_and_the_file() {
    let dir = std::env::temp_dir().join(format!("sqdm-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad-kernel.json");
    std::fs::write(&cfg, r#"{"learner": {"kernel": "isotropc"}}"#).unwrap();
    let out = bin()
        .args(["scan", "--ff", "previous", "--out"])
        .arg(dir.join("out"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("kernel \"isotropc\""), "{err}");
    assert!(err.contains("bad-kernel.json"), "{err}");
    // Nothing was scanned.
    assert!(!dir.join("out").join("report.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_misspelt_source_lists_the_sources() {
    let out = bin().args(["scan", "--ff", "fitcc"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("sod-sw") && err.contains("fitc"), "{err}");
}

/// What a person sees when the learner cannot be reached: one `error:` paragraph that says what
/// to do, each cause once, no backtrace even with RUST_BACKTRACE set.
#[test]
fn connection_errors_are_one_readable_paragraph() {
    for (server, says) in [
        ("127.0.0.1:1", "write http://127.0.0.1:1"),
        ("http://127.0.0.1:1", "no learner listens there"),
    ] {
        let out = bin()
            .args(["scan", "--ff", "fitc", "--server", server])
            .env("RUST_BACKTRACE", "1")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{err}");
        assert!(err.starts_with("error: "), "{err}");
        assert!(err.contains(says), "{err}");
        assert!(
            !err.contains("backtrace") && !err.contains("Caused by"),
            "{err}"
        );
        for line in err
            .lines()
            .filter(|l| l.trim_start().starts_with("caused by: "))
        {
            let cause = line.trim_start().trim_start_matches("caused by: ");
            assert_eq!(err.matches(cause).count(), 1, "{cause:?} repeated in {err}");
        }
    }
}

#[test]
fn an_output_directory_that_cannot_be_made_is_named() {
    let dir = std::env::temp_dir().join(format!("sqdm-cli-file-{}", std::process::id()));
    std::fs::write(&dir, b"a file where the output directory should go").unwrap();
    let out = bin()
        .args(["scan", "--ff", "previous", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains(&format!(
            "cannot create the directory {}",
            dir.join("out").display()
        )),
        "{err}"
    );
    let _ = std::fs::remove_file(&dir);
}
