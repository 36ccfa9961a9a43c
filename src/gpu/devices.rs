//! `dmc devices`: every adapter wgpu sees, with the tile shapes the GPU engine takes on it.

use std::sync::Arc;

use serde::Serialize;

use crate::error::{Error, Result};

use super::context::{adapters, instance, summarize, AdapterSummary, GpuContext, NO_ADAPTER};
use super::tune::{self, TileReport, TunePolicy};

/// One adapter as `dmc devices` reports it: its summary and its tile shapes.
#[derive(Clone, Debug, Serialize)]
pub struct DeviceReport {
    #[serde(flatten)]
    /// The adapter's summary.
    pub adapter: AdapterSummary,
    /// The GEMM and attention tiles the GPU engine takes on it (cached, measured or default).
    pub tiles: Vec<TileReport>,
}

/// Every adapter with its tiles: the cached choice (or the default) without `tune`; with `tune`
/// each adapter is opened and every class measured again and cached ([`TunePolicy::Measure`]).
/// Cache warnings go to stderr.
pub fn device_reports(tune: bool) -> Result<Vec<DeviceReport>> {
    let inst = instance();
    let mut out = Vec::new();
    for a in adapters(&inst) {
        let summary = summarize(&a);
        let tuned = if tune {
            let ctx = Arc::new(GpuContext::open(&a)?);
            tune::choose(&ctx, TunePolicy::Measure)?
        } else {
            tune::cached(&summary)
        };
        for w in &tuned.warnings {
            eprintln!("{w}");
        }
        out.push(DeviceReport { adapter: summary, tiles: tuned.reports });
    }
    Ok(out)
}

/// Print [`device_reports`] as a table or as JSON (`dmc devices [--json] [--tune]`).
pub fn print_devices(json: bool, tune: bool) -> Result<()> {
    let list = device_reports(tune)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&list).map_err(|e| Error::Gpu(e.to_string()))?);
        return Ok(());
    }
    if list.is_empty() {
        println!("{NO_ADAPTER}");
        return Ok(());
    }
    for (i, r) in list.iter().enumerate() {
        let a = &r.adapter;
        println!(
            "[{i}] {} ({}, {}; driver {} {})",
            a.name, a.device_type, a.backend, a.driver, a.driver_info
        );
        println!(
            "    f16 {}  subgroups {}  timestamps {}  max buffer {} MiB  max storage binding {} MiB  \
             workgroup storage {} KiB  invocations {}{}",
            yes(a.shader_f16),
            yes(a.subgroups),
            yes(a.timestamps),
            a.max_buffer_size >> 20,
            a.max_storage_binding >> 20,
            a.max_workgroup_storage >> 10,
            a.max_invocations,
            if a.is_real_gpu { "" } else { "  (software; --backend auto skips it)" }
        );
        println!("    tiles (GEMM TMxTNxBK, attention QBxKTxDHS):");
        for line in tune::describe(&r.tiles) {
            println!("      {line}");
        }
    }
    Ok(())
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}
