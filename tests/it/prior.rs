//! Prior geometry, sigma rules, separation report, mode draws and quotas (docs/method.md, "The prior").

use dmc::prior::{stratified_quotas, Embedding, Prior, PriorSpec, SigmaChoice, SigmaRule};
use dmc::rng::seed_key;
use dmc::stats::{chi2_quantile, normal_cdf};

fn spec(k: usize, d: usize, delta: f64, e: Embedding) -> PriorSpec {
    let mut s = PriorSpec::new(k, d, delta);
    s.embedding = Some(e);
    s.seed = 7;
    s
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn simplex_embeddings_are_isometric() {
    for (k, d, e) in [
        (2, 2, Embedding::Pad),
        (4, 4, Embedding::Pad),
        (4, 160, Embedding::Pad),
        (3, 2, Embedding::Helmert),
        (9, 8, Embedding::Helmert),
        (9, 160, Embedding::Helmert),
        (3, 2, Embedding::Spread),
        (9, 160, Embedding::Spread),
    ] {
        let delta = 2.5;
        let p = Prior::build(&spec(k, d, delta, e)).unwrap();
        assert_eq!((p.modes(), p.dim()), (k, d));
        let want = delta * (2.0 * k as f64 / (k as f64 - 1.0)).sqrt();
        for m in &p.means {
            assert!((norm(m) - delta).abs() < 1e-12, "{e:?} k={k} D={d}: |mu| = {}", norm(m));
        }
        for (i, j, dist) in p.pairwise() {
            assert!((dist - want).abs() < 1e-12, "{e:?} k={k} D={d} pair ({i},{j}): {dist} vs {want}");
        }
    }
    // pad uses only the first k coordinates; spread uses all of them
    let p = Prior::build(&spec(3, 10, 1.0, Embedding::Pad)).unwrap();
    assert!(p.means.iter().all(|m| m[3..].iter().all(|&x| x == 0.0)));
    let s = Prior::build(&spec(3, 10, 1.0, Embedding::Spread)).unwrap();
    assert!(s.means.iter().all(|m| m[3..].iter().any(|&x| x.abs() > 1e-3)));
}

#[test]
fn embedding_limits_and_defaults() {
    let e = Prior::build(&spec(3, 2, 1.0, Embedding::Pad)).unwrap_err();
    assert!(e.to_string().contains("pad needs modes <= dim"), "{e}");
    assert_eq!(e.exit_code(), 2);
    assert!(Prior::build(&spec(4, 2, 1.0, Embedding::Helmert)).unwrap_err().to_string().contains("helmert"));
    assert_eq!(Embedding::default_for(2, 2), Embedding::Pad);
    assert_eq!(Embedding::default_for(3, 2), Embedding::Helmert);
    assert_eq!(Embedding::default_for(4, 2), Embedding::Sphere);
    for bad in [
        PriorSpec::new(1, 2, 1.0),
        PriorSpec::new(2, 2, 0.0),
        PriorSpec::new(2, 2, -1.0),
        PriorSpec::new(2, 0, 1.0),
    ] {
        assert_eq!(Prior::build(&bad).unwrap_err().exit_code(), 2);
    }
    let mut c = PriorSpec::new(2, 2, 1.0);
    c.confidence = 1.0;
    assert!(Prior::build(&c).unwrap_err().to_string().contains("confidence"));
}

#[test]
fn sphere_is_the_regular_polygon_in_2d_and_spreads_in_higher_d() {
    for k in [4usize, 5, 7] {
        let p = Prior::build(&spec(k, 2, 3.0, Embedding::Sphere)).unwrap();
        let side = 2.0 * 3.0 * (std::f64::consts::PI / k as f64).sin();
        for i in 0..k {
            assert!((norm(&p.means[i]) - 3.0).abs() < 1e-12);
            let j = (i + 1) % k;
            let d = norm(&[p.means[i][0] - p.means[j][0], p.means[i][1] - p.means[j][1]]);
            assert!((d - side).abs() < 1e-12, "k={k}: side {d} vs {side}");
        }
        assert!((p.min_distance().0 - side).abs() < 1e-12);
    }
    // 6 points on S^2: the octahedron (min distance sqrt 2 on the unit sphere)
    let p = Prior::build(&spec(6, 3, 1.0, Embedding::Sphere)).unwrap();
    assert!(p.means.iter().all(|m| (norm(m) - 1.0).abs() < 1e-12));
    assert!(
        (p.min_distance().0 - 2f64.sqrt()).abs() < 2e-3,
        "octahedron min distance {}",
        p.min_distance().0
    );
    // deterministic
    assert_eq!(p, Prior::build(&spec(6, 3, 1.0, Embedding::Sphere)).unwrap());
}

#[test]
fn sigma_rules_and_separation_report() {
    let chi = chi2_quantile(2, 0.95);
    assert!((chi - 5.9915).abs() < 1e-4);
    assert!((chi2_quantile(160, 0.95) - 190.516).abs() < 1e-3);
    for rule in [SigmaRule::Paper, SigmaRule::Disjoint] {
        let mut s = PriorSpec::new(3, 2, 2.0);
        s.sigma = SigmaChoice::Rule(rule);
        let p = Prior::build(&s).unwrap();
        let d = 2.0 * 3f64.sqrt();
        let want = if rule == SigmaRule::Paper { d } else { d / 2.0 } / chi.sqrt();
        assert!((p.sigmas[0] - want).abs() < 1e-9);
        let rep = p.separation(0.95).unwrap();
        let v = rep.rules.iter().find(|r| r.rule == rule).unwrap();
        assert!(v.holds && (v.radius - v.limit).abs() < 1e-9);
    }
    let mut s = PriorSpec::new(4, 4, 1.5);
    s.sigma = SigmaChoice::Given(0.8);
    let p = Prior::build(&s).unwrap();
    let rep = p.separation(0.9).unwrap();
    let w = rep.worst_pair.unwrap();
    assert!((w.bayes_error - normal_cdf(-w.distance / (2.0 * 0.8))).abs() < 1e-15);
    assert!((rep.chi2_exact - chi2_quantile(4, 0.9)).abs() < 1e-12);
    // Bayes error by simulation: classify draws of component i by the nearer mean
    let (mut wrong, n) = (0usize, 200_000u64);
    let mut g = dmc::rng::PhiloxStream::new(3, 9);
    for _ in 0..n {
        let x: Vec<f64> = (0..4).map(|j| p.means[w.i][j] + 0.8 * g.normal()).collect();
        let di: f64 = (0..4).map(|j| (x[j] - p.means[w.i][j]).powi(2)).sum();
        let dj: f64 = (0..4).map(|j| (x[j] - p.means[w.j][j]).powi(2)).sum();
        wrong += (dj < di) as usize;
    }
    let e = wrong as f64 / n as f64;
    assert!((e - w.bayes_error).abs() < 5.0 * (w.bayes_error / n as f64).sqrt(), "{e} vs {}", w.bayes_error);
}

#[test]
fn empirical_prior_from_labelled_data() {
    let x = vec![0.0, 0.0, 2.0, 2.0, 10.0, 10.0, 12.0, 14.0, 11.0, 12.0];
    let labels = vec![0, 0, 1, 1, 1];
    let p = Prior::empirical(&x, 2, &labels, 2).unwrap();
    assert_eq!(p.means[0], vec![1.0, 1.0]);
    assert_eq!(p.means[1], vec![11.0, 12.0]);
    assert!((p.sigmas[0] - 1.0).abs() < 1e-12);
    assert!((p.sigmas[1] - ((2.0 / 3.0 + 8.0 / 3.0) / 2.0f64).sqrt()).abs() < 1e-12);
    assert_eq!(p.weights, vec![0.4, 0.6]);
    assert!(Prior::empirical(&x, 2, &[0, 0, 0, 0, 1], 2).unwrap_err().to_string().contains("mode 1"));
    assert!(Prior::empirical(&x, 2, &[0, 0, 5, 1, 1], 2).unwrap_err().to_string().contains("label 5"));
}

#[test]
fn mode_draws_and_quotas() {
    let w = [0.4, 0.3, 0.22, 0.08];
    let q = stratified_quotas(1001, &w).unwrap();
    assert_eq!(q.iter().sum::<usize>(), 1001);
    for (qi, wi) in q.iter().zip(&w) {
        assert!((*qi as f64 - wi * 1001.0).abs() < 1.0);
    }
    assert_eq!(stratified_quotas(3, &[1.0, 1.0, 1.0, 1.0]).unwrap(), vec![1, 1, 1, 0]);
    let key = seed_key(5);
    let n = 100_000u64;
    let mut c = [0usize; 4];
    for i in 0..n {
        c[Prior::draw_mode(&w, key, i)] += 1;
    }
    for l in 0..4 {
        let f = c[l] as f64 / n as f64;
        assert!((f - w[l]).abs() < 5.0 * (w[l] * (1.0 - w[l]) / n as f64).sqrt(), "mode {l}: {f}");
    }
    // each draw is the one of docs/method.md, "Determinism": word 0 of Philox at counter [0, 0xffffffff,
    // n_lo, n_hi], mapped to ((x >> 8) + 0.5) / 2^24, then the first mode whose cumulative weight exceeds it
    // (written out here instead of through rng::mode_uniform / rng::counter)
    for i in (0..2000u64).chain([1 << 32, (1 << 32) + 17, u64::MAX]) {
        let x = dmc::rng::philox4x32_10(key, [0, 0xffff_ffff, i as u32, (i >> 32) as u32])[0];
        let u = ((x >> 8) as f64 + 0.5) / 16_777_216.0;
        let want = (0..4).find(|&l| u < w[..=l].iter().sum::<f64>()).unwrap();
        assert_eq!(Prior::draw_mode(&w, key, i), want, "trajectory {i}: u = {u}");
    }
}
