//! Every launcher's contract against the shaders' own reflection (naga, no GPU needed): the
//! parameter structs' sizes and field offsets, the binding tables (group, binding, buffer kind,
//! access, name) and the activation codes.

use naga::{AddressSpace, Module, ScalarKind, StorageAccess, TypeInner};

use super::super::recorder::PARAMS_WINDOW;
use super::super::shaders::{preprocess, Kernel};
use super::{interface, Access, Act, Uniform};

fn parse(k: Kernel) -> Module {
    let src = k.source();
    naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| panic!("{}: {}", k.file(), e.emit_to_string(&src)))
}

/// A WGSL struct member: `(name, offset, size, scalar kind)`.
type Member = (String, u32, u32, ScalarKind);

/// The WGSL struct's name, size and members.
fn members(module: &Module, ty: naga::Handle<naga::Type>) -> (String, u32, Vec<Member>) {
    let t = &module.types[ty];
    let TypeInner::Struct { members, span } = &t.inner else {
        panic!("{:?} is not a struct", t.name);
    };
    let fields = members
        .iter()
        .map(|m| {
            let inner = &module.types[m.ty].inner;
            let kind = match inner {
                TypeInner::Scalar(s) | TypeInner::Vector { scalar: s, .. } => s.kind,
                TypeInner::Array { base, .. } => match module.types[*base].inner {
                    TypeInner::Scalar(s) => s.kind,
                    ref other => panic!("array of {other:?} in a parameter struct"),
                },
                other => panic!("member {:?} of type {other:?} in a parameter struct", m.name),
            };
            (m.name.clone().unwrap_or_default(), m.offset, inner.size(module.to_ctx()), kind)
        })
        .collect();
    (t.name.clone().unwrap_or_default(), *span, fields)
}

fn check_uniform(k: Kernel, u: &Uniform, module: &Module, ty: naga::Handle<naga::Type>) {
    let file = k.file();
    let (name, span, wgsl) = members(module, ty);
    assert_eq!(name, u.wgsl, "{file}: the uniform's struct");
    assert_eq!(span as usize, u.size, "{file}: size of {name} (WGSL) and of the Rust struct");
    assert!(u.size as u64 <= PARAMS_WINDOW, "{file}: {name} exceeds the uniform window");
    let real = |n: &str| !n.starts_with('_');
    let rust: Vec<_> = u.fields.iter().filter(|f| real(f.0)).collect();
    let shader: Vec<_> = wgsl.iter().filter(|f| real(&f.0)).collect();
    let names = |v: &[&Member]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(
        rust.iter().map(|f| f.0.to_string()).collect::<Vec<_>>(),
        names(&shader),
        "{file}: the fields of {name} (Rust, then WGSL)"
    );
    for (r, s) in rust.iter().zip(&shader) {
        assert_eq!((r.1, r.2), (s.1 as usize, s.2 as usize), "{file}: {name}.{} (offset, size)", r.0);
        let float = r.3.contains("f32");
        assert_eq!(
            float,
            s.3 == ScalarKind::Float,
            "{file}: {name}.{}: {} in Rust, {:?} in WGSL",
            r.0,
            r.3,
            s.3
        );
    }
    // padding covers the rest: the real fields' bytes plus the padding's add up to the size
    let covered: usize = u.fields.iter().map(|f| f.2).sum();
    assert_eq!(covered, u.size, "{file}: {name} has holes");
}

#[test]
fn parameter_structs_and_binding_tables_match_the_shaders() {
    for k in Kernel::ALL {
        let module = parse(k);
        let file = k.file();
        let itf = interface(k);
        let mut bound: Vec<_> =
            module.global_variables.iter().filter_map(|(_, v)| v.binding.map(|b| (b, v))).collect();
        bound.sort_by_key(|(b, _)| (b.group, b.binding));
        assert_eq!(bound.len(), itf.storage.len() + 1, "{file}: bindings (storage + the uniform)");
        for (i, (b, v)) in bound.iter().enumerate() {
            assert_eq!((b.group, b.binding), (0, i as u32), "{file}: binding {i}");
            let name = v.name.as_deref().unwrap_or("");
            match itf.storage.get(i) {
                Some(want) => {
                    assert_eq!(name, want.name, "{file}: storage binding {i}");
                    let AddressSpace::Storage { access } = v.space else {
                        panic!("{file}: binding {i} ({name}) is not a storage buffer: {:?}", v.space);
                    };
                    let rw = access.contains(StorageAccess::STORE);
                    assert_eq!(rw, want.access == Access::ReadWrite, "{file}: access of {name}");
                }
                None => {
                    assert_eq!(
                        v.space,
                        AddressSpace::Uniform,
                        "{file}: binding {i} ({name}) is not the uniform"
                    );
                    check_uniform(k, &itf.params, &module, v.ty);
                }
            }
        }
    }
}

#[test]
fn activation_codes_match_the_shader() {
    let src = preprocess("activation.wgsl", &[]);
    let module = naga::front::wgsl::parse_str(&src).expect("activation.wgsl parses");
    let constant = |name: &str| -> u32 {
        let (_, c) = module
            .constants
            .iter()
            .find(|(_, c)| c.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("activation.wgsl has no {name}"));
        match module.global_expressions[c.init] {
            naga::Expression::Literal(naga::Literal::U32(v)) => v,
            ref e => panic!("{name} = {e:?}"),
        }
    };
    for a in Act::ALL {
        assert_eq!(a.code(), constant(&format!("ACT_{}", a.wgsl_name())), "{a:?}");
        let grad =
            if a == Act::None { "ACT_NONE".to_string() } else { format!("ACT_{}_GRAD", a.wgsl_name()) };
        assert_eq!(a.grad_code(), constant(&grad), "{a:?} derivative");
    }
    // every module that applies an activation takes it from activation.wgsl
    for k in [Kernel::Gemm { vec4: false, f16: false }, Kernel::GemmT { f16: false }, Kernel::Elementwise] {
        let s = k.source();
        assert_eq!(s.matches("fn activate(").count(), 1, "{}", k.file());
        assert!(s.contains("const ACT_SILU: u32"), "{}", k.file());
    }
}
