//! Each kernel's WGSL uniform against its Rust twin, word by word.

use dsup_wgpu::gpu::shader::{Kernel, Spec};
use dsup_wgpu::gpu::uniform::Scalar;
use dsup_wgpu::kernels::ALL;

use super::{expand, validate};

/// The words of a WGSL struct in order: (byte offset, scalar, member name); vector and array
/// components take their member's name, nested struct members `outer.inner`.
fn wgsl_words(
    module: &naga::Module,
    ty: naga::Handle<naga::Type>,
    base: u32,
    name: &str,
) -> Vec<(usize, Scalar, String)> {
    let scalar = |s: naga::Scalar| match (s.kind, s.width) {
        (naga::ScalarKind::Uint, 4) => Scalar::U32,
        (naga::ScalarKind::Sint, 4) => Scalar::I32,
        (naga::ScalarKind::Float, 4) => Scalar::F32,
        other => panic!("{name}: a uniform word of {other:?}"),
    };
    match &module.types[ty].inner {
        naga::TypeInner::Scalar(s) => vec![(base as usize, scalar(*s), name.to_string())],
        naga::TypeInner::Vector { size, scalar: s } => (0..*size as u32)
            .map(|i| ((base + 4 * i) as usize, scalar(*s), name.to_string()))
            .collect(),
        naga::TypeInner::Array {
            base: element,
            size: naga::ArraySize::Constant(n),
            stride,
        } => (0..n.get())
            .flat_map(|i| wgsl_words(module, *element, base + i * stride, name))
            .collect(),
        naga::TypeInner::Struct { members, .. } => members
            .iter()
            .flat_map(|m| {
                let member = m.name.as_deref().unwrap_or("?");
                let path = if name.is_empty() {
                    member.to_string()
                } else {
                    format!("{name}.{member}")
                };
                wgsl_words(module, m.ty, base + m.offset, &path)
            })
            .collect(),
        other => panic!("{name}: a uniform member of {other:?}"),
    }
}

type Words = Vec<(usize, Scalar, String)>;

/// The module's one uniform, as words.
fn uniform_words(name: &str, source: &str) -> (usize, Words) {
    let module = validate(name, source);
    let uniforms: Vec<_> = module
        .global_variables
        .iter()
        .filter(|(_, v)| v.space == naga::AddressSpace::Uniform)
        .collect();
    assert_eq!(uniforms.len(), 1, "{name}: one uniform");
    let ty = uniforms[0].1.ty;
    let size = module.types[ty].inner.size(module.to_ctx()) as usize;
    (size, wgsl_words(&module, ty, 0, ""))
}

fn rust_words(k: &Kernel) -> Words {
    k.params
        .words()
        .into_iter()
        .map(|w| (w.offset, w.scalar, w.field))
        .collect()
}

/// Where a WGSL uniform's words and the Rust twin's disagree: offset, scalar type, or name. A
/// word the shader leaves unused may be named `_...` there whatever Rust calls it; every other
/// name must be Rust's (so a Rust padding word is padding in the shader too).
fn uniform_mismatch(wgsl: &Words, rust: &Words) -> Option<String> {
    if wgsl.len() != rust.len() {
        return Some(format!("{} WGSL words, {} Rust", wgsl.len(), rust.len()));
    }
    let unused = |name: &str| {
        name.rsplit('.')
            .next()
            .is_some_and(|last| last.starts_with('_'))
    };
    wgsl.iter()
        .zip(rust)
        .find(|(w, r)| w.0 != r.0 || w.1 != r.1 || (w.2 != r.2 && !unused(&w.2)))
        .map(|(w, r)| format!("WGSL {w:?} against Rust {r:?}"))
}

/// Each kernel's WGSL uniform and its Rust twin agree word by word.
#[test]
fn uniforms_match_their_rust_twins() {
    for k in ALL {
        let (size, wgsl) = uniform_words(k.name, &expand(k, &Spec::new()));
        assert_eq!(size, k.params.size, "{}::{}: sizes differ", k.name, k.entry);
        if let Some(m) = uniform_mismatch(&wgsl, &rust_words(k)) {
            panic!("{}::{}: {m}", k.name, k.entry);
        }
    }
}

/// The comparison fails on two swapped fields (same type), a field of another type, and a
/// shader reading a word Rust pads.
#[test]
fn the_uniform_comparison_catches_swaps() {
    let k = ALL.iter().find(|k| k.name == "scoring").expect("scoring");
    let source = expand(k, &Spec::new());
    let rust = rust_words(k);
    assert_eq!(
        uniform_mismatch(&uniform_words("scoring", &source).1, &rust),
        None
    );
    let mutants = [
        (
            "swapped",
            "    in_batch: u32,",
            "    out_batch: u32,",
            "    out_batch: u32,",
            "    in_batch: u32,",
        ),
        ("retyped", "    _pad1: u32,", "    _pad1: f32,", "", ""),
        ("read padding", "    _pad0: u32,", "    pad0: u32,", "", ""),
    ];
    for (what, a, a2, b, b2) in mutants {
        let mutant = if b.is_empty() {
            source.replacen(a, a2, 1)
        } else {
            source
                .replacen(a, "@A@", 1)
                .replacen(b, b2, 1)
                .replacen("@A@", a2, 1)
        };
        assert_ne!(mutant, source, "{what}");
        let (_, words) = uniform_words(what, &mutant);
        assert!(uniform_mismatch(&words, &rust).is_some(), "{what}");
    }
}
