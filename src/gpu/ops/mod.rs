//! One launcher per kernel module of `kernels/`, each beside its parameter struct (the twin of the
//! WGSL struct of the same name) and its binding table ([`Interface`]). `layout_tests` checks
//! both against the shaders' own reflection (naga), so drift fails `cargo test` on any machine.

/// A `#[repr(C)]` parameter struct (Pod, zero by default) and its [`Uniform`] layout as the
/// associated const `LAYOUT`, from one definition: `params! { "WgslName" pub struct Name { .. } }`.
macro_rules! params {
    (
        $wgsl:literal
        $(#[$m:meta])*
        $v:vis struct $name:ident {
            $($(#[$fm:meta])* $fv:vis $f:ident : $ty:ty),* $(,)?
        }
    ) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        $v struct $name {
            $($(#[$fm])* $fv $f: $ty),*
        }

        impl $name {
            /// The memory layout the WGSL twin must match (checked against naga's reflection).
            #[allow(dead_code)]
            pub const LAYOUT: $crate::gpu::ops::Uniform = $crate::gpu::ops::Uniform {
                wgsl: $wgsl,
                size: ::std::mem::size_of::<$name>(),
                fields: &[$((
                    stringify!($f),
                    ::std::mem::offset_of!($name, $f),
                    ::std::mem::size_of::<$ty>(),
                    stringify!($ty),
                )),*],
            };
        }
    };
}

pub mod attention;
pub mod channels;
pub mod conv1d;
pub mod elementwise;
pub mod gemm;
pub mod group_norm;
pub mod layer_norm;
pub mod philox_probe;
pub mod reverse;
pub mod rows;

#[cfg(test)]
mod layout_tests;

use super::shaders::Kernel;

pub use attention::{AttentionParams, AttnBwdParams, ATTENTION_MAX_HEAD};
pub use channels::{ChannelParams, RowCopy};
pub use conv1d::ConvParams;
pub use elementwise::EwParams;
pub use gemm::{gemm_tile, Act, GemmParams, Resid};
pub use group_norm::{GnBwdParams, GroupNormParams};
pub use layer_norm::{LayerNormParams, LnBwdParams};
pub use reverse::ReverseParams;
pub use rows::RowsParams;

/// How a kernel uses one storage binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

/// One storage binding of group 0: the WGSL variable's name and its access.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Binding {
    /// The variable's name in the shader.
    pub name: &'static str,
    /// Read-only or read-write.
    pub access: Access,
}

/// A read-only storage binding.
pub const fn read(name: &'static str) -> Binding {
    Binding { name, access: Access::Read }
}

/// A read-write storage binding.
pub const fn write(name: &'static str) -> Binding {
    Binding { name, access: Access::ReadWrite }
}

/// The memory layout of a parameter struct: its size and each field's `(name, offset, size,
/// Rust type)`, from the Rust definition itself (the `params!` macro).
#[derive(Clone, Copy, Debug)]
pub struct Uniform {
    /// The name of the WGSL twin struct.
    pub wgsl: &'static str,
    /// `size_of` the Rust struct.
    pub size: usize,
    /// Fields in declaration order; names starting with `_` are padding.
    pub fields: &'static [(&'static str, usize, usize, &'static str)],
}

/// What a kernel module binds: its storage buffers at bindings `0..storage.len()` of group 0
/// (the order every launcher passes them in), then its parameter struct as a uniform with a
/// dynamic offset at binding `storage.len()`.
#[derive(Clone, Copy, Debug)]
pub struct Interface {
    /// Storage bindings in binding order.
    pub storage: &'static [Binding],
    /// The uniform's layout.
    pub params: Uniform,
}

/// The binding table and parameter layout of kernel module `k` (every variant of a module
/// shares them).
pub fn interface(k: Kernel) -> Interface {
    match k {
        Kernel::Gemm { .. } | Kernel::GemmT { .. } => gemm::INTERFACE,
        Kernel::LayerNorm => layer_norm::INTERFACE,
        Kernel::LayerNormBwd => layer_norm::BWD_INTERFACE,
        Kernel::Attention => attention::INTERFACE,
        Kernel::AttentionBwd => attention::BWD_INTERFACE,
        Kernel::Rows => rows::INTERFACE,
        Kernel::Reverse => reverse::INTERFACE,
        Kernel::PhiloxProbe => philox_probe::INTERFACE,
        Kernel::Elementwise => elementwise::INTERFACE,
        Kernel::Conv1d => conv1d::INTERFACE,
        Kernel::GroupNorm => group_norm::INTERFACE,
        Kernel::GroupNormBwd => group_norm::BWD_INTERFACE,
        Kernel::Channels => channels::INTERFACE,
    }
}
