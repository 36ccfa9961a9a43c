//! Probe a model's clean prediction `xhat_0` at small t, where the ideal is close to
//! `x_t - m_t mu_L` (for a coupled model of mode L; `x_t` itself at t = 1):
//! `cargo run --release --example probe -- MODEL`. A noise or velocity network's output is
//! converted with mode 0's prior component.
use dmc::model::ModelFile;
use dmc::nn::{Denoiser, Extra};
use dmc::schedule::Schedule;

fn main() {
    let p = std::env::args().nth(1).expect("usage: probe MODEL.safetensors");
    let m = ModelFile::load(&p).unwrap().model;
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let sched = Schedule::new(m.meta.schedule.kind, m.meta.schedule.train_steps).unwrap();
    let (d, sigma) = (m.meta.arch.dim(), m.prior.sigmas[0]);
    println!("prediction {}", m.meta.prediction.name());
    for t in [1usize, 10, 50, 200] {
        let xs: Vec<f32> = vec![0.9, 0.9, 1.1, 0.9, 0.9, 1.1, 1.1, 1.1, 0.5, 0.5, 1.5, 1.5];
        let mut out = net.forward_batch(&xs, 6, t, &Extra::default());
        if let Some(c) = m.meta.prediction.to_x0(&sched, t, m.meta.sigma_data()) {
            for (x, f) in xs.chunks(d).zip(out.chunks_mut(d)) {
                c.apply(x, m.prior.mean(0), sigma, f);
            }
        }
        println!(
            "t={t}: in {:?}\n      xhat_0 {:?}",
            xs,
            out.iter().map(|v| (v * 1000.0).round() / 1000.0).collect::<Vec<_>>()
        );
    }
}
