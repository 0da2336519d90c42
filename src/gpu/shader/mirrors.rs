//! Texture mirrors in shader source: how kernels read them (sampled or storage textures) and
//! the `// mirror` / `// mirror_store` lines that declare them, expanded after the unrolls.

use std::fmt::Write as _;

use super::{Access, Kernel};

/// The most mirrors one kernel reads (LayerNorm: x, y, gamma and beta): storage-texture reads
/// need as many storage textures per shader stage.
pub const MAX_MIRRORS_PER_KERNEL: u32 = 4;

/// How a pipeline's kernels read texture mirrors.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Hash)]
pub enum MirrorReads {
    /// `textureLoad` of a sampled `texture_2d<f32>` at level 0: what every adapter has.
    #[default]
    Sampled,
    /// `textureLoad` of a read-only storage texture (`rgba32float`; `rgba16float` for the
    /// bindings whose bit is set in `f16_bindings`). On llvmpipe this skips the per-lane mip
    /// level arithmetic of a sampled fetch (see [`Tuning`](crate::gpu::Tuning)).
    Storage {
        /// Bit `b` set: binding `b` is an `rgba16float` mirror (f16 weights).
        f16_bindings: u32,
    },
}

impl MirrorReads {
    /// The storage texture format of binding `b`'s mirror, `None` when sampled.
    pub fn storage_format(self, binding: u32) -> Option<wgpu::TextureFormat> {
        match self {
            Self::Sampled => None,
            Self::Storage { f16_bindings } if f16_bindings >> binding & 1 == 1 => {
                Some(wgpu::TextureFormat::Rgba16Float)
            }
            Self::Storage { .. } => Some(wgpu::TextureFormat::Rgba32Float),
        }
    }
}

/// Replaces each `// mirror BINDING NAME FUNCTION` line by the binding and its read function,
/// and each `// mirror_store BINDING NAME FUNCTION` line by the binding and its store function.
pub(super) fn expand_mirrors(
    kernel: &Kernel,
    source: &str,
    reads: MirrorReads,
) -> Result<String, String> {
    let mut out = String::with_capacity(source.len() + 256);
    for line in source.lines() {
        let trimmed = line.trim();
        let (decl, directive, access) = if let Some(d) = trimmed.strip_prefix("// mirror ") {
            (d, "mirror", Access::Texture)
        } else if let Some(d) = trimmed.strip_prefix("// mirror_store ") {
            (d, "mirror_store", Access::TextureStore)
        } else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let name = kernel.name;
        let parts: Vec<&str> = decl.split_whitespace().collect();
        let [binding, var, function] = parts[..] else {
            return Err(format!(
                "kernel '{name}': expected `// {directive} BINDING NAME FUNCTION`, got `{trimmed}`"
            ));
        };
        let binding: u32 = binding
            .parse()
            .map_err(|_| format!("kernel '{name}': mirror binding `{binding}` is not a number"))?;
        if kernel.bindings.get(binding as usize) != Some(&access) {
            return Err(format!(
                "kernel '{name}': mirror '{var}' at binding {binding}, which the kernel does not declare as Access::{access:?}"
            ));
        }
        let at = "vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT)";
        if access == Access::TextureStore {
            let _ = writeln!(
                out,
                "@group(0) @binding({binding}) var {var}: texture_storage_2d<rgba32float, write>;"
            );
            let _ = writeln!(
                out,
                "fn {function}(i: u32, value: vec4<f32>) {{\n    textureStore({var}, {at}, value);\n}}"
            );
            continue;
        }
        let (ty, load) = match reads.storage_format(binding) {
            None => (
                "texture_2d<f32>".to_string(),
                format!("textureLoad({var}, {at}, 0)"),
            ),
            Some(format) => (
                format!(
                    "texture_storage_2d<{}, read>",
                    if format == wgpu::TextureFormat::Rgba16Float {
                        "rgba16float"
                    } else {
                        "rgba32float"
                    }
                ),
                format!("textureLoad({var}, {at})"),
            ),
        };
        let _ = writeln!(out, "@group(0) @binding({binding}) var {var}: {ty};");
        let _ = writeln!(
            out,
            "fn {function}(i: u32) -> vec4<f32> {{\n    return {load};\n}}"
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shader::{specialise, Spec};

    const MIRRORED: Kernel = Kernel {
        name: "t",
        source: "// unroll q < 1\n// mirror 2 w texel_w\n// end unroll\n",
        entry: "main",
        bindings: &[Access::Uniform, Access::Read, Access::Texture],
        params: crate::gpu::uniform::UniformLayout::NONE,
        host: &[],
        spec: &[],
    };

    #[test]
    fn mirrors_expand_to_the_asked_reads() {
        let sampled = specialise(&MIRRORED, &Spec::new(), MirrorReads::Sampled).unwrap();
        assert!(sampled.starts_with(
            "@group(0) @binding(2) var w: texture_2d<f32>;\nfn texel_w(i: u32) -> vec4<f32> {\n"
        ));
        assert!(
            sampled.contains("textureLoad(w, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), 0)")
        );
        let f32_storage = MirrorReads::Storage {
            f16_bindings: 0b011,
        };
        let storage = specialise(&MIRRORED, &Spec::new(), f32_storage).unwrap();
        assert!(storage.contains("var w: texture_storage_2d<rgba32float, read>;"));
        assert!(storage.contains("textureLoad(w, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT))"));
        let f16_storage = MirrorReads::Storage {
            f16_bindings: 0b100,
        };
        let storage = specialise(&MIRRORED, &Spec::new(), f16_storage).unwrap();
        assert!(storage.contains("var w: texture_storage_2d<rgba16float, read>;"));
    }

    #[test]
    fn stored_mirrors_expand_to_write_only_storage_textures() {
        const STORING: Kernel = Kernel {
            name: "t",
            source: "// mirror_store 1 v_tex store_v\n",
            entry: "main",
            bindings: &[Access::Uniform, Access::TextureStore],
            params: crate::gpu::uniform::UniformLayout::NONE,
            host: &[],
            spec: &[],
        };
        for reads in [
            MirrorReads::Sampled,
            MirrorReads::Storage { f16_bindings: 0 },
        ] {
            let out = specialise(&STORING, &Spec::new(), reads).unwrap();
            assert!(out.starts_with(
                "@group(0) @binding(1) var v_tex: texture_storage_2d<rgba32float, write>;\nfn store_v(i: u32, value: vec4<f32>) {\n"
            ));
            assert!(out.contains(
                "textureStore(v_tex, vec2<u32>(i & MIRROR_MASK, i >> MIRROR_SHIFT), value);"
            ));
        }
        let read_as_store = expand_mirrors(
            &MIRRORED,
            "// mirror_store 2 w store_w",
            MirrorReads::Sampled,
        )
        .unwrap_err();
        assert!(
            read_as_store.contains("Access::TextureStore"),
            "{read_as_store}"
        );
        let store_as_read =
            expand_mirrors(&STORING, "// mirror 1 w texel_w", MirrorReads::Sampled).unwrap_err();
        assert!(store_as_read.contains("Access::Texture"), "{store_as_read}");
    }

    #[test]
    fn a_mirror_must_be_a_texture_binding_of_the_kernel() {
        for (line, needle) in [
            (
                "// mirror 1 w texel_w",
                "does not declare as Access::Texture",
            ),
            (
                "// mirror 7 w texel_w",
                "does not declare as Access::Texture",
            ),
            ("// mirror x w texel_w", "not a number"),
            (
                "// mirror 2 w",
                "expected `// mirror BINDING NAME FUNCTION`",
            ),
        ] {
            let err = expand_mirrors(&MIRRORED, line, MirrorReads::Sampled).unwrap_err();
            assert!(err.contains(needle) && err.contains("'t'"), "{line}: {err}");
        }
    }
}
