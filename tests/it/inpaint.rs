//! Start/goal inpainting in the sampler (maze): the pinned coordinates equal the scene's
//! condition exactly in data units, every other coordinate still comes from the chain, and a
//! request that cannot be inpainted fails before any work.

use dmc::model::{random_model, Normalizer};
use dmc::nn::{ArchConfig, Denoiser, MlpConfig};
use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Scenes};
use dmc::task::task_with;

#[test]
fn inpainted_coordinates_equal_the_condition_and_the_rest_still_varies() {
    let h = 3;
    let maze = task_with("maze", Some(h)).unwrap();
    let pairs = maze.inpaint_pairs().unwrap();
    assert_eq!(pairs, vec![(0, 0), (1, 1), (12, 2), (13, 3)]);
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 6 * h,
        hidden: 16,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: Some(4),
        labels: None,
    });
    let mut m = random_model(arch, 3, 4);
    m.normalizer = Normalizer {
        shift: (0..18).map(|i| 0.5 * i as f32).collect(),
        scale: (0..18).map(|i| 1.0 + 0.25 * i as f32).collect(),
    };
    let spec = ModelSpec::from_model(&m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let cond = vec![1.5f32, 2.25, 7.0, 3.5, 4.0, 1.0, 2.0, 9.5];
    let mut req = Request::new(Modes::Counts(vec![3, 0, 4]));
    req.method = Method::Coupled;
    req.steps = Some(6);
    req.scenes = Some(Scenes {
        count: 2,
        tokens: 0,
        features: 0,
        ctx: Vec::new(),
        mask: Vec::new(),
        cond: Some(cond.clone()),
    });
    let mut run = |req: &Request| {
        let (mut x, mut sc) = (Vec::new(), Vec::new());
        Sampler::new(&spec, &mut b)
            .run(
                req,
                &mut |blk| {
                    x.extend_from_slice(blk.samples);
                    sc.extend_from_slice(blk.scene);
                    Ok(())
                },
                &mut |_| {},
            )
            .unwrap();
        (x, sc)
    };
    let (plain, _) = run(&req);
    req.inpaint = Some(pairs.clone());
    let (x, scenes) = run(&req);
    assert_eq!(x.len(), 14 * 18);
    for (r, &s) in scenes.iter().enumerate() {
        for &(j, c) in &pairs {
            let want = cond[s as usize * 4 + c];
            assert!(
                (x[r * 18 + j] - want).abs() <= 1e-5 * want.abs().max(1.0),
                "row {r} x[{j}] = {} want {want}",
                x[r * 18 + j]
            );
        }
        assert!(plain[r * 18] != x[r * 18], "row {r}: without inpainting x[0] is free");
    }
    // the free coordinates still differ between rows of one scene
    assert!(x[2] != x[18 + 2]);
    // a pair outside D or the condition fails before any work
    req.inpaint = Some(vec![(18, 0)]);
    let e = Sampler::new(&spec, &mut b).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("x[18]"), "{e}");
    req.inpaint = Some(vec![(0, 4)]);
    let e = Sampler::new(&spec, &mut b).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("cond[4]"), "{e}");
}

#[test]
fn horizon_belongs_to_the_maze() {
    assert_eq!(task_with("maze", Some(64)).unwrap().dim(), 384);
    let e = task_with("drive", Some(64)).err().unwrap();
    assert!(e.to_string().contains("maze task only"), "{e}");
    let e = task_with("maze", Some(1)).err().unwrap();
    assert!(e.to_string().contains("--horizon 1"), "{e}");
}
