use dmc::model::ModelFile;
use dmc::nn::{Denoiser, Extra};
fn main() {
    let p = std::env::args().nth(1).unwrap();
    let m = ModelFile::load(&p).unwrap().model;
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    for t in [1usize, 10, 50, 200] {
        let xs: Vec<f32> = vec![0.9, 0.9, 1.1, 0.9, 0.9, 1.1, 1.1, 1.1, 0.5, 0.5, 1.5, 1.5];
        let out = net.forward_batch(&xs, 6, t, &Extra::default());
        println!(
            "t={t}: in {:?}\n      out {:?}",
            xs,
            out.iter().map(|v| (v * 1000.0).round() / 1000.0).collect::<Vec<_>>()
        );
    }
}
