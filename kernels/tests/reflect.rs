//! Every kernel module, reflected with naga (wgpu's shader compiler, no
//! device needed), agrees with its Rust declarations in `src/`: the
//! uniform `Params` block (field names, offsets, sizes, total size), the
//! storage bindings and their access, the entry points and the override
//! constants; and it validates in both weight types within the portable
//! limit of 8 storage buffers per stage.

use std::collections::BTreeSet;

use autograsp_kernels::{Access, Kernel};
use naga::{AddressSpace, StorageAccess, TypeInner};

fn parse(kernel: Kernel, weights_f16: bool) -> (naga::Module, String) {
    let src = kernel.specialised_source(weights_f16);
    let module = naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| {
        panic!(
            "{}.wgsl (f16 weights: {weights_f16}): {}",
            kernel.name(),
            e.emit_to_string(&src)
        )
    });
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| {
        panic!(
            "{}.wgsl (f16 weights: {weights_f16}): {}",
            kernel.name(),
            e.emit_to_string(&src)
        )
    });
    (module, src)
}

/// (name, offset, size) of the WGSL uniform struct at binding 0, and its span.
fn wgsl_params(kernel: Kernel, module: &naga::Module) -> (Vec<(String, usize, usize)>, usize) {
    let uniforms: Vec<_> = module
        .global_variables
        .iter()
        .filter(|(_, g)| {
            g.binding
                .as_ref()
                .is_some_and(|b| b.group == 0 && b.binding == 0)
        })
        .collect();
    assert_eq!(
        uniforms.len(),
        1,
        "{}: one variable at binding 0",
        kernel.name()
    );
    let (_, var) = uniforms[0];
    assert_eq!(
        var.space,
        AddressSpace::Uniform,
        "{}: binding 0 is the uniform",
        kernel.name()
    );
    let ty = &module.types[var.ty];
    assert_eq!(
        ty.name.as_deref(),
        Some("Params"),
        "{}: binding 0 type",
        kernel.name()
    );
    let TypeInner::Struct { members, span } = &ty.inner else {
        panic!("{}: binding 0 is not a struct", kernel.name());
    };
    let fields = members
        .iter()
        .map(|m| {
            (
                m.name.clone().unwrap_or_default(),
                m.offset as usize,
                module.types[m.ty].inner.size(module.to_ctx()) as usize,
            )
        })
        .collect();
    (fields, *span as usize)
}

#[test]
fn params_blocks_match_the_rust_structs() {
    for kernel in Kernel::ALL {
        let spec = kernel.spec();
        for f16 in [false, true] {
            let (module, _) = parse(kernel, f16);
            let (wgsl, span) = wgsl_params(kernel, &module);
            let rust: Vec<(String, usize, usize)> = spec
                .params
                .iter()
                .map(|f| (f.name.to_string(), f.offset, f.size))
                .collect();
            assert_eq!(
                wgsl,
                rust,
                "{}: WGSL Params (left) vs Rust Params (right)",
                kernel.name()
            );
            assert_eq!(span, spec.params_size, "{}: Params size", kernel.name());
        }
    }
}

#[test]
fn storage_bindings_match_the_access_table() {
    for kernel in Kernel::ALL {
        let spec = kernel.spec();
        assert!(
            spec.storage.len() <= 8,
            "{}: over 8 storage buffers",
            kernel.name()
        );
        let (module, _) = parse(kernel, false);
        let mut seen = BTreeSet::new();
        for (_, var) in module.global_variables.iter() {
            let Some(binding) = &var.binding else {
                continue;
            };
            assert_eq!(binding.group, 0, "{}: only group 0 is bound", kernel.name());
            if binding.binding == 0 {
                continue;
            }
            let AddressSpace::Storage { access } = var.space else {
                panic!(
                    "{}: binding {} is not a storage buffer",
                    kernel.name(),
                    binding.binding
                );
            };
            let slot = binding.binding as usize - 1;
            let expected = spec.storage.get(slot).unwrap_or_else(|| {
                panic!(
                    "{}: WGSL binds {} but the Rust side declares {} storage buffers",
                    kernel.name(),
                    binding.binding,
                    spec.storage.len()
                )
            });
            let actual = if access.contains(StorageAccess::STORE) {
                Access::ReadWrite
            } else {
                Access::Read
            };
            assert_eq!(
                actual,
                *expected,
                "{}: access of binding {} ({:?})",
                kernel.name(),
                binding.binding,
                var.name
            );
            seen.insert(binding.binding as usize);
        }
        let declared: BTreeSet<usize> = (1..=spec.storage.len()).collect();
        assert_eq!(seen, declared, "{}: bound slots", kernel.name());
    }
}

#[test]
fn entry_points_and_overrides_match() {
    for kernel in Kernel::ALL {
        let spec = kernel.spec();
        let (module, _) = parse(kernel, false);
        let entries: BTreeSet<&str> = module
            .entry_points
            .iter()
            .map(|e| e.name.as_str())
            .collect();
        let declared: BTreeSet<&str> = spec.entry_points.iter().copied().collect();
        assert_eq!(entries, declared, "{}: entry points", kernel.name());
        let overrides: BTreeSet<&str> = module
            .overrides
            .iter()
            .filter_map(|(_, o)| o.name.as_deref())
            .collect();
        let declared: BTreeSet<&str> = spec.overrides.iter().copied().collect();
        assert_eq!(overrides, declared, "{}: override constants", kernel.name());
    }
}

#[test]
fn weight_type_prelude_only_where_declared() {
    for kernel in Kernel::ALL {
        let src = kernel.specialised_source(true);
        assert_eq!(
            src.contains("alias wt"),
            kernel.spec().weight_type,
            "{}",
            kernel.name()
        );
        assert_eq!(
            kernel.spec().source.contains("wt>") || kernel.spec().source.contains("wt("),
            kernel.spec().weight_type,
            "{}: uses `wt` iff it declares weights",
            kernel.name()
        );
    }
}
