//! Kernel descriptions and the specialisation preprocessor.
//!
//! WGSL `override` constants cannot size function-local arrays, and register tiles are exactly such
//! arrays, so specialisation is textual: a line of the form
//!
//! ```text
//! const TM: u32 = 4u; // spec
//! ```
//!
//! keeps its declaration, and its value is replaced when a specialisation names `TM`.
//!
//! Register tiles must also be *unrolled* by hand: drivers that do not unroll a loop keep an
//! indexed local array in scratch memory (lavapipe: 8x slower for 64 accumulators, measured), and
//! separate variables avoid that. A block
//!
//! ```text
//! // unroll i < TM
//!     let x{i} = a[row{i} + k];
//! // end unroll
//! ```
//!
//! repeats its lines for `i = 0, 1, .., TM - 1` (TM a constant of the shader, after
//! specialisation), writing the number in place of `{i}`; blocks nest.
//!
//! A variant that needs other bindings or builtins (not just other values) chooses its lines
//! with a `bool` spec constant (a nonzero `u32` counts as true):
//!
//! ```text
//! // if STORAGE
//! @group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
//! // else
//! // mirror 1 x_tex texel_x
//! // end if
//! ```
//!
//! keeps the lines before `// else` when `STORAGE` holds and those after it otherwise (`// if
//! !STORAGE` negates; `// else` is optional; blocks nest with each other and with unrolls). One
//! constant decides both halves, so no two halves can be on at once. The naga test validates
//! every shader under every combination of the constants its `// if` lines name, and the
//! variants the wrappers build.
//!
//! Values the Rust side owns (flag bits of a uniform, the texture-mirror layout, array bounds a
//! wrapper checks against) are declared in the shader without a value,
//!
//! ```text
//! const FLAG_RELU: u32 = host;
//! ```
//!
//! and filled from [`Kernel::host`] (or, for the mirror layout, from [`GLOBAL_HOST`]); a missing
//! or unused value is an error, so the two sides cannot drift apart.
//!
//! A tensor's texture mirror (see `gpu::tensor`) is declared with its binding, its name and the
//! function that reads vec4 `i` of the tensor,
//!
//! ```text
//! // mirror 2 b_tex texel_b
//! ```
//!
//! which expands, after the unrolls, to the binding and that function in the form
//! [`MirrorReads`] asks for: a sampled `texture_2d<f32>` or a read-only storage texture of the
//! mirror's format. The binding must be an [`Access::Texture`] of the kernel. A kernel writing
//! a texture-only tensor's mirror declares it the same way,
//!
//! ```text
//! // mirror_store 2 v_tex store_v
//! ```
//!
//! which expands to a write-only `rgba32float` storage texture and `fn store_v(i: u32, value:
//! vec4<f32>)` storing vec4 `i`; the binding must be an [`Access::TextureStore`].

mod blocks;
mod mirrors;

use std::fmt::Write as _;

pub use blocks::conditions;
use blocks::expand_blocks;
use mirrors::expand_mirrors;

use crate::gpu::uniform::UniformLayout;
pub use mirrors::{MirrorReads, MAX_MIRRORS_PER_KERNEL};

/// How a kernel uses one binding of bind group 0; the index in [`Kernel::bindings`] is the
/// `@binding` number.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    /// The kernel's uniform parameters; only ever binding 0, filled from
    /// [`DispatchDesc::params`](crate::gpu::DispatchDesc::params).
    Uniform,
    /// A `read` storage binding.
    Read,
    /// A `read_write` storage binding the kernel only writes: what was there before is never
    /// read (every output in `shaders/`). The memory planner relies on that.
    ReadWrite,
    /// A `read_write` storage binding whose previous contents the kernel reads (an
    /// accumulation): a read and a write for the memory planner.
    Update,
    /// The tensor's texture mirror (see `gpu::tensor`), declared by a `// mirror` line and read
    /// as [`MirrorReads`] says.
    Texture,
    /// An application's `texture_2d<f32>` (camera images), bound per call outside
    /// [`Engine::dispatch`](crate::Engine::dispatch).
    Sampled,
    /// The mirror of a tensor that exists only as its texture (made by
    /// [`Engine::texture_tensor`](crate::Engine::texture_tensor)), written whole texels as a
    /// write-only `rgba32float` storage texture: declared by a `// mirror_store` line. Its
    /// readers read that texture, so no copy from a buffer ever precedes them. Like
    /// [`Access::ReadWrite`], what was there before is never read.
    TextureStore,
}

impl Access {
    /// Whether the dispatch reads the tensor's contents.
    pub fn reads(self) -> bool {
        matches!(
            self,
            Access::Read | Access::Texture | Access::Sampled | Access::Update
        )
    }

    /// Whether the dispatch writes the tensor.
    pub fn writes(self) -> bool {
        matches!(
            self,
            Access::ReadWrite | Access::Update | Access::TextureStore
        )
    }

    /// Whether the binding is a buffer of the tensor (not its texture).
    pub fn is_buffer(self) -> bool {
        matches!(self, Access::Read | Access::ReadWrite | Access::Update)
    }
}

/// A compute entry point in one of the `.wgsl` files under `shaders/`, as one variant: the
/// whole value (source, entry, bindings, own constants) identifies its pipelines, so two
/// variants that differ anywhere never share one.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub struct Kernel {
    /// The variant's name: its shader's file stem, then what sets the variant apart
    /// (`matmul_tex_sg_partials`); with the entry point, unique among the kernels. Used in
    /// pipeline names, profiles and errors.
    pub name: &'static str,
    /// The WGSL source before host constants and specialisation are applied.
    pub source: &'static str,
    /// The `@compute` function to run.
    pub entry: &'static str,
    /// How the entry point uses each binding of bind group 0, in `@binding` order.
    pub bindings: &'static [Access],
    /// The Rust twin of the shader's uniform struct ([`UniformLayout::NONE`] without one).
    pub params: UniformLayout,
    /// The shader's `= host;` constants that are particular to it.
    pub host: &'static [(&'static str, u32)],
    /// The variant's own `// spec` values, under every caller's [`Spec`]: what makes its
    /// bindings, builtins or workgroup shape differ from the shader's defaults. A caller may
    /// repeat one but not give it another value.
    pub spec: &'static [(&'static str, Literal)],
}

impl Kernel {
    /// The constants a pipeline of this kernel is specialised with: its own, then the
    /// caller's. Fails where the caller contradicts one of its own.
    pub fn specialisation(&self, caller: &Spec) -> Result<Spec, String> {
        let mut spec = caller.clone();
        for (name, value) in self.spec {
            match caller.entries().find(|(n, _)| n == name) {
                Some((_, given)) if given != value.wgsl() => {
                    return Err(format!(
                        "kernel '{}' is the variant with {name} = {}; a caller asked for {given}",
                        self.name,
                        value.wgsl()
                    ))
                }
                _ => spec = spec.with(name, *value),
            }
        }
        Ok(spec)
    }
}

/// A `// spec` value a [`Kernel`] fixes for its variant.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Literal {
    /// A `bool` constant (`// if` conditions).
    Bool(bool),
    /// A `u32` constant.
    U32(u32),
}

impl SpecValue for Literal {
    fn wgsl(&self) -> String {
        match self {
            Literal::Bool(b) => b.wgsl(),
            Literal::U32(v) => v.wgsl(),
        }
    }
}

/// `= host;` constants any shader may declare: the texture-mirror layout of `gpu::tensor`.
pub const GLOBAL_HOST: &[(&str, u32)] = &[
    ("MIRROR_SHIFT", crate::gpu::tensor::MIRROR_SHIFT),
    ("MIRROR_MASK", crate::gpu::tensor::MIRROR_WIDTH - 1),
];

/// Values substituted for `// spec` constants. Kept sorted so equal sets give equal cache keys.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Spec(Vec<(&'static str, String)>);

impl Spec {
    /// No substitutions: the shader's own defaults.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the `// spec` constant `name` to `value`, replacing an earlier value for it.
    pub fn with(mut self, name: &'static str, value: impl SpecValue) -> Self {
        let text = value.wgsl();
        match self.0.binary_search_by(|(n, _)| n.cmp(&name)) {
            Ok(i) => self.0[i].1 = text,
            Err(i) => self.0.insert(i, (name, text)),
        }
        self
    }

    /// The substitutions as `(name, WGSL literal)`, sorted by name.
    pub fn entries(&self) -> impl Iterator<Item = (&'static str, &str)> {
        self.0.iter().map(|(n, v)| (*n, v.as_str()))
    }

    /// Whether no constant is substituted.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// A Rust value that can stand in for a `// spec` constant.
pub trait SpecValue {
    /// The value as a WGSL literal (`8u`, `true`).
    fn wgsl(&self) -> String;
}

impl SpecValue for u32 {
    fn wgsl(&self) -> String {
        format!("{self}u")
    }
}

impl SpecValue for bool {
    fn wgsl(&self) -> String {
        self.to_string()
    }
}

/// The kernel's source with its host constants filled in, its own constants and `spec` applied
/// ([`Kernel::specialisation`]) and its mirrors read as `reads` says.
pub fn specialise(kernel: &Kernel, spec: &Spec, reads: MirrorReads) -> Result<String, String> {
    let spec = kernel.specialisation(spec)?;
    let filled = fill_host_constants(kernel.name, kernel.source, kernel.host)?;
    let unrolled = specialise_source(kernel.name, &filled, &spec)?;
    expand_mirrors(kernel, &unrolled, reads)
}

/// Replaces every `const NAME: u32 = host;` with the value from `own` or [`GLOBAL_HOST`].
/// Fails for a declaration without a value, for one not of that exact form (another type, a
/// trailing comment) and for an entry of `own` the shader does not declare.
pub fn fill_host_constants(
    kernel: &str,
    source: &str,
    own: &[(&str, u32)],
) -> Result<String, String> {
    let mut used = vec![false; own.len()];
    let mut out = String::with_capacity(source.len() + 64);
    for (number, line) in source.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        if !code.contains("= host") {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let name = code
            .trim()
            .strip_prefix("const ")
            .and_then(|d| d.strip_suffix("= host;"))
            .and_then(|d| d.split_once(':'))
            .filter(|(_, ty)| ty.trim() == "u32")
            .map(|(name, _)| name.trim())
            .filter(|_| code.trim() == line.trim())
            .ok_or_else(|| {
                format!(
                    "kernel '{kernel}' line {}: a host constant is written `const NAME: u32 = host;`, alone on its line: `{}`",
                    number + 1,
                    line.trim()
                )
            })?;
        let value = match own.iter().position(|(n, _)| *n == name) {
            Some(i) => {
                used[i] = true;
                own[i].1
            }
            None => GLOBAL_HOST
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| *v)
                .ok_or_else(|| {
                    format!("kernel '{kernel}' declares host constant '{name}', which has no value")
                })?,
        };
        let indent = &line[..line.len() - line.trim_start().len()];
        let _ = writeln!(out, "{indent}const {name}: u32 = {value}u;");
    }
    if let Some(i) = used.iter().position(|u| !u) {
        return Err(format!(
            "kernel '{kernel}' has no `= host;` constant named '{}'",
            own[i].0
        ));
    }
    Ok(out)
}

/// Applies `spec` to `source`. Fails if a named constant is not a `// spec` line of the shader,
/// so a typo cannot silently leave the default in place.
pub fn specialise_source(kernel: &str, source: &str, spec: &Spec) -> Result<String, String> {
    let mut used = vec![false; spec.0.len()];
    let mut out = String::with_capacity(source.len() + 64);
    for line in source.lines() {
        match parse_spec_line(line) {
            Some((indent, name, ty)) => {
                if let Some(i) = spec.0.iter().position(|(n, _)| *n == name) {
                    used[i] = true;
                    let _ = writeln!(out, "{indent}const {name}: {ty} = {}; // spec", spec.0[i].1);
                    continue;
                }
                out.push_str(line);
            }
            None => out.push_str(line),
        }
        out.push('\n');
    }
    if let Some(i) = used.iter().position(|u| !u) {
        return Err(format!(
            "kernel '{kernel}' has no `// spec` constant named '{}'",
            spec.0[i].0
        ));
    }
    expand_blocks(kernel, &out)
}

fn parse_spec_line(line: &str) -> Option<(&str, &str, &str)> {
    let body = line.strip_suffix("// spec")?.trim_end();
    let indent_len = line.len() - line.trim_start().len();
    let decl = body.trim_start().strip_prefix("const ")?;
    let (name, rest) = decl.split_once(':')?;
    let (ty, _) = rest.split_once('=')?;
    Some((&line[..indent_len], name.trim(), ty.trim()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_only_named_constants() {
        let src = "const TM: u32 = 4u; // spec\n  const OK: bool = false; // spec\nconst X = 1u;\n";
        let out =
            specialise_source("t", src, &Spec::new().with("TM", 8u32).with("OK", true)).unwrap();
        assert_eq!(
            out,
            "const TM: u32 = 8u; // spec\n  const OK: bool = true; // spec\nconst X = 1u;\n"
        );
    }

    #[test]
    fn unknown_constant_is_an_error() {
        let err = specialise_source(
            "t",
            "const TM: u32 = 4u; // spec\n",
            &Spec::new().with("TN", 2u32),
        );
        assert!(err.unwrap_err().contains("'TN'"));
    }

    #[test]
    fn host_constants_come_from_rust_and_must_match() {
        let src = "const FLAG_A: u32 = host;\n  const MIRROR_SHIFT: u32 = host;\nlet x = 1u;\n";
        let out = fill_host_constants("t", src, &[("FLAG_A", 4)]).unwrap();
        assert_eq!(
            out,
            "const FLAG_A: u32 = 4u;\n  const MIRROR_SHIFT: u32 = 10u;\nlet x = 1u;\n"
        );
        let missing = fill_host_constants("t", src, &[]).unwrap_err();
        assert!(missing.contains("'FLAG_A'"), "{missing}");
        let unused = fill_host_constants("t", "let x = 1u;\n", &[("FLAG_B", 1)]).unwrap_err();
        assert!(unused.contains("'FLAG_B'"), "{unused}");
        for malformed in ["const A: i32 = host;\n", "const A: u32 = host; // why\n"] {
            let err = fill_host_constants("t", malformed, &[("A", 1)]).unwrap_err();
            assert!(err.contains("line 1"), "{err}");
        }
    }
}
