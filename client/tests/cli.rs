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
