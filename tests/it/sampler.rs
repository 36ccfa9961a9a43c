//! The batched Sampler on the CPU engine — the analytic-Gaussian backbone test and the
//! determinism contract of docs/method.md, "Determinism".

use dmc::analytic::{AnalyticNet, GaussianModes};
use dmc::model::random_model;
use dmc::nn::{ArchConfig, Denoiser, MlpConfig, TransformerConfig};
use dmc::prior::{Prior, PriorSpec, SigmaChoice};
use dmc::process::SamplerKind;
use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Scenes};
use dmc::schedule::{Schedule, ScheduleKind, Spacing};

fn collect(
    spec: &ModelSpec,
    backend: &mut dyn dmc::backend::Backend,
    req: &Request,
) -> (Vec<f32>, Vec<i64>, Vec<i64>) {
    let (mut s, mut m, mut sc) = (Vec::new(), Vec::new(), Vec::new());
    let mut next = 0usize;
    Sampler::new(spec, backend)
        .run(
            req,
            &mut |b| {
                assert_eq!(b.start, next, "blocks arrive in order");
                next += b.modes.len();
                s.extend_from_slice(b.samples);
                m.extend_from_slice(b.modes);
                sc.extend_from_slice(b.scene);
                Ok(())
            },
            &mut |_| {},
        )
        .unwrap();
    (s, m, sc)
}

#[test]
fn analytic_gaussian_through_the_batched_sampler() {
    let schedule = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let data = GaussianModes {
        means: vec![vec![1.5, 1.0], vec![-1.5, 0.8], vec![0.0, -1.8]],
        stds: vec![0.35, 0.45, 0.4],
        weights: vec![0.5, 0.3, 0.2],
    };
    let mut ps = PriorSpec::new(3, 2, 5.0);
    ps.sigma = SigmaChoice::Given(0.5);
    let prior = Prior::build(&ps).unwrap();
    let spec = ModelSpec::new(schedule.clone(), &prior);
    let (sched, ts) = (schedule.clone(), schedule.timesteps(1000, Spacing::Trailing).unwrap());
    let mut backend = CpuBackend::new(AnalyticNet { data: data.clone(), schedule, prior }, None).unwrap();
    let n = 6000usize;
    let mut req = Request::new(Modes::Counts(vec![n, n, n]));
    req.batch_size = 1500; // chunks straddle modes
    req.seed = 99;
    let (s, m, _) = collect(&spec, &mut backend, &req);
    for l in 0..3 {
        let rows: Vec<&[f32]> =
            s.chunks(2).zip(&m).filter(|(_, &ml)| ml == l as i64).map(|(r, _)| r).collect();
        assert_eq!(rows.len(), n);
        for j in 0..2 {
            let mean = rows.iter().map(|r| r[j] as f64).sum::<f64>() / n as f64;
            let var = rows.iter().map(|r| (r[j] as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            let s2 = data.stds[l].powi(2);
            assert!((mean - data.means[l][j]).abs() < 4.0 * (s2 / n as f64).sqrt(), "mode {l}: mean {mean}");
            // 1000 DDPM steps: the exact variance of this chain (the papers' closed form, so the
            // sampler's own discretisation bias is in the reference, not in the band), within 4
            // standard errors of a sample variance, 4 sqrt(2 / 6000) = 7.3% (was 5 SE at n = 2000
            // plus 2%, i.e. 17.8%)
            let vc = dmc::testing::exact_chain_variance(|t| sched.abar(t), &ts, true, data.stds[l], 0.5);
            assert!(
                (var - vc).abs() < 4.0 * vc * (2.0 / n as f64).sqrt(),
                "mode {l}: var {var} vs exact chain {vc} (data {s2})"
            );
        }
    }
}

fn mlp_model() -> dmc::model::ModelFile {
    random_model(
        ArchConfig::Mlp(MlpConfig {
            dim: 5,
            hidden: 16,
            blocks: 2,
            ratio: 2,
            time_dim: 8,
            cond_dim: None,
            labels: None,
        }),
        3,
        42,
    )
}

fn small_request() -> Request {
    let mut r = Request::new(Modes::Mixture { n: 300, weights: None, stratified: false });
    r.steps = Some(6);
    r.seed = 0xdead_beef_0000_0001;
    r
}

#[test]
fn same_seed_same_bits_for_any_batch_size_threads_and_shards() {
    for sampler in [SamplerKind::Ddpm, SamplerKind::DpmPp2m, SamplerKind::DpmPp2mSde] {
        same_bits_for(sampler);
    }
}

fn same_bits_for(sampler: SamplerKind) {
    let m = mlp_model();
    let spec = ModelSpec::from_model(&m).unwrap();
    let run = |batch: usize, threads: usize, shard: Option<(usize, usize)>| {
        let mut b =
            CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), Some(threads)).unwrap();
        let mut req = small_request();
        req.sampler = sampler;
        req.batch_size = batch;
        req.shard = shard;
        collect(&spec, &mut b, &req)
    };
    let base = run(4096, 2, None);
    assert_eq!(base.0.len(), 300 * 5);
    assert!(base.0.iter().all(|v| v.is_finite()));
    for (batch, threads) in [(1usize, 1usize), (7, 2), (4096, 1), (129, 2)] {
        assert!(run(batch, threads, None) == base, "batch {batch} threads {threads} differ");
    }
    let mut cat = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..3 {
        let s = run(64, 2, Some((i, 3)));
        cat.0.extend(s.0);
        cat.1.extend(s.1);
        cat.2.extend(s.2);
    }
    assert!(cat == base, "shards 0/3, 1/3, 2/3 concatenated differ from one run");
    // a different seed changes the samples
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let mut req = small_request();
    req.sampler = sampler;
    req.seed += 1;
    assert!(collect(&spec, &mut b, &req).0 != base.0);
}

#[test]
fn modes_layout_unimodal_and_context_scenes() {
    let m = mlp_model();
    let spec = ModelSpec::from_model(&m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let mut req = small_request();
    req.modes = Modes::Counts(vec![2, 0, 3]);
    let (_, modes, _) = collect(&spec, &mut b, &req);
    assert_eq!(modes, vec![0, 0, 2, 2, 2]);
    req.modes = Modes::Mixture { n: 10, weights: Some(vec![0.5, 0.3, 0.2]), stratified: true };
    assert_eq!(collect(&spec, &mut b, &req).1, vec![0, 0, 0, 0, 0, 1, 1, 1, 2, 2]);
    // unimodal ignores the prior: two modes give the same trajectories for the same n
    req.method = Method::Unimodal;
    req.modes = Modes::Counts(vec![0, 4, 0]);
    let a = collect(&spec, &mut b, &req).0;
    req.modes = Modes::Counts(vec![0, 0, 4]);
    assert_eq!(collect(&spec, &mut b, &req).0, a);
    req.method = Method::Coupled;
    assert_ne!(collect(&spec, &mut b, &req).0, a);
    // errors
    req.modes = Modes::Counts(vec![1, 2]);
    let mut bad = |r: &Request| {
        Sampler::new(&spec, &mut b).run(r, &mut |_| Ok(()), &mut |_| {}).unwrap_err().to_string()
    };
    assert!(bad(&req).contains("2 given for 3 modes"));
    req.modes = Modes::Counts(vec![1, 1, 1]);
    req.steps = Some(5000);
    assert!(bad(&req).contains("sampling steps"));
    req.steps = Some(3);
    req.shard = Some((3, 3));
    assert!(bad(&req).contains("--shard 3/3"));

    // transformer with context: scenes multiply the request, n enumerates (scene, mode, sample)
    let tm = random_model(
        ArchConfig::Transformer(TransformerConfig {
            dim: 6,
            tokens: 3,
            width: 8,
            heads: 2,
            layers: 1,
            ratio: 2,
            time_dim: 8,
            ctx_dim: Some(4),
            ctx_layers: 1,
            cond_dim: None,
            labels: None,
        }),
        3,
        7,
    );
    let tspec = ModelSpec::from_model(&tm).unwrap();
    let mut tb = CpuBackend::new(Denoiser::<f32>::new(&tm.meta.arch, &tm.weights).unwrap(), None).unwrap();
    let mut g = dmc::rng::PhiloxStream::new(1, 1);
    let scenes = Scenes {
        count: 2,
        tokens: 5,
        features: 4,
        ctx: (0..40).map(|_| g.normal() as f32).collect(),
        mask: vec![true, true, false, true, false, true, true, true, true, true],
        cond: None,
    };
    let mut req = small_request();
    req.modes = Modes::Counts(vec![1, 2, 1]);
    req.scenes = Some(scenes.clone());
    let (s, modes, scene) = collect(&tspec, &mut tb, &req);
    assert_eq!(modes, vec![0, 1, 1, 2, 0, 1, 1, 2]);
    assert_eq!(scene, vec![0, 0, 0, 0, 1, 1, 1, 1]);
    assert!(s[..24] != s[24..], "the two scenes give different trajectories");
    // without context the model refuses
    req.scenes = None;
    assert!(Sampler::new(&tspec, &mut tb).run(&req, &mut |_| Ok(()), &mut |_| {}).is_err());
    let _ = SamplerKind::Ddim;
}

#[test]
fn transformer_with_context_gives_the_same_bits_for_any_batch_size() {
    // small chunks run in small padded blocks: a row's bits must not depend on its neighbours
    let tm = random_model(
        ArchConfig::Transformer(TransformerConfig {
            dim: 10,
            tokens: 5,
            width: 12,
            heads: 3,
            layers: 2,
            ratio: 2,
            time_dim: 8,
            ctx_dim: Some(4),
            ctx_layers: 1,
            cond_dim: None,
            labels: None,
        }),
        3,
        11,
    );
    let spec = ModelSpec::from_model(&tm).unwrap();
    let mut g = dmc::rng::PhiloxStream::new(2, 1);
    let scenes = Scenes {
        count: 2,
        tokens: 3,
        features: 4,
        ctx: (0..24).map(|_| g.normal() as f32).collect(),
        mask: vec![true, false, true, true, true, true],
        cond: None,
    };
    let run = |batch: usize, threads: usize| {
        let mut b = CpuBackend::new(Denoiser::<f32>::new(&tm.meta.arch, &tm.weights).unwrap(), Some(threads))
            .unwrap();
        let mut req = small_request();
        req.modes = Modes::Counts(vec![70, 3, 90]);
        req.scenes = Some(scenes.clone());
        req.batch_size = batch;
        collect(&spec, &mut b, &req)
    };
    let base = run(4096, 2);
    for (batch, threads) in [(1usize, 1usize), (5, 2), (37, 1), (130, 2)] {
        assert!(run(batch, threads) == base, "batch {batch} threads {threads} differ");
    }
}
