//! The math commands: `dmc schedule` and `dmc prior` outputs and their errors.

use std::process::Command;

fn dmc(args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_dmc")).args(args).output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

#[test]
fn schedule_json_has_every_table() {
    let (code, out, _) = dmc(&[
        "schedule",
        "--train-steps",
        "100",
        "--schedule",
        "cosine",
        "--steps",
        "10",
        "--spacing",
        "linspace",
        "--json",
    ]);
    assert_eq!(code, 0, "{out}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for k in ["betas", "alphas_cumprod", "eta", "c0", "c1", "cmu", "posterior_variance"] {
        assert_eq!(v[k].as_array().unwrap().len(), 100, "{k}");
    }
    let ts: Vec<u64> = v["timesteps"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    assert_eq!(ts, vec![100, 89, 78, 67, 56, 45, 34, 23, 12, 1]);
    assert_eq!(v["eta"][0].as_f64().unwrap(), 1.0);
    let (code, out, err) = dmc(&["schedule", "--train-steps", "7", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["timesteps"].as_array().unwrap().len(), 7);
    // the shift's fraction: eta_t / eta_T by default, (1 - a_t) / (1 - a_T) with revert
    let f = |v: &serde_json::Value| -> Vec<f64> {
        v["shift_fraction"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
    };
    let (eta_t, f_eta) = (v["eta"].as_array().unwrap().clone(), f(&v));
    for (e, fe) in eta_t.iter().zip(&f_eta) {
        assert!((fe - e.as_f64().unwrap() / eta_t[6].as_f64().unwrap()).abs() < 1e-15);
    }
    let (code, out, err) = dmc(&["schedule", "--train-steps", "7", "--shift-schedule", "revert", "--json"]);
    assert_eq!(code, 0, "{err}");
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(r["shift"], "revert");
    let ab: Vec<f64> = r["alphas_cumprod"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    for (t, fr) in f(&r).iter().enumerate() {
        let want = (1.0 - ab[t].sqrt()) / (1.0 - ab[6].sqrt());
        assert!((fr - want).abs() < 1e-12, "t {}: {fr} vs {want}", t + 1);
    }
    assert_ne!(r["cmu"], v["cmu"], "the shift changes cmu");
    assert_eq!(r["c0"], v["c0"], "and nothing else");
}

#[test]
fn prior_json_report() {
    let (code, out, err) =
        dmc(&["prior", "--modes", "4", "--dim", "2", "--delta", "2", "--sigma-rule", "disjoint", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["embedding"], "sphere");
    assert_eq!(v["means"].as_array().unwrap().len(), 4);
    assert!((v["chi2"]["exact"].as_f64().unwrap() - 5.991464547).abs() < 1e-6);
    assert!(v["chi2"]["wilson_hilferty"].as_f64().is_some());
    assert!(v["worst_bayes_error"].as_f64().unwrap() > 0.0);
    assert_eq!(v["rules"].as_array().unwrap().len(), 2);
    assert_eq!(v["pairwise"].as_array().unwrap().len(), 6);
}

#[test]
fn impossible_parameters_give_one_line_and_exit_2() {
    for (args, needle) in [
        (vec!["prior", "--modes", "1", "--dim", "2"], "modes must be at least 2"),
        (vec!["prior", "--modes", "3", "--dim", "2", "--embedding", "pad"], "pad needs modes <= dim"),
        (vec!["prior", "--modes", "3", "--dim", "2", "--delta", "0"], "delta must be positive"),
        (vec!["prior", "--modes", "3", "--dim", "2", "--confidence", "1.5"], "confidence"),
        (vec!["prior", "--modes", "3", "--dim", "2", "--sigma", "-1"], "sigma must be positive"),
        (vec!["schedule", "--train-steps", "0"], "at least 1"),
        (vec!["schedule", "--train-steps", "10", "--steps", "11"], "sampling steps"),
    ] {
        let (code, out, err) = dmc(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(out.is_empty());
        assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"));
    }
    let (code, _, _) = dmc(&["prior", "--modes", "x", "--dim", "2"]);
    assert_eq!(code, 2);
}
