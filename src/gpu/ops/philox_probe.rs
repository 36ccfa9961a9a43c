//! `philox_probe.wgsl`: Philox words and normals for the tests.

use super::super::buffer::GBuf;
use super::super::recorder::Recorder;
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `philox_probe.wgsl`.
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("probe_in"), write("probe_words"), write("probe_normals")],
    params: ProbeParams::LAYOUT,
};

params! {
"ProbeParams"
struct ProbeParams {
    count: u32,
    raw: u32,
    _pad: [u32; 2],
}
}

impl Recorder {
    /// Philox words `[count, 4]` and normals `[count, 4]` of `input [count, 8]` = (key, counter,
    /// 2 unused words) per probe; with `raw` the counter words are used as the Philox output.
    pub fn philox_probe(&mut self, input: &GBuf, words: &GBuf, normals: &GBuf, count: usize, raw: bool) {
        let p = ProbeParams { count: count as u32, raw: raw as u32, _pad: [0; 2] };
        self.push(
            Kernel::PhiloxProbe,
            "philox_probe",
            (0, 0, 0),
            &[input, words, normals],
            &p,
            [count.div_ceil(64) as u32, 1, 1],
        );
    }
}
