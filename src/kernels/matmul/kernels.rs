//! The GEMM shaders as kernels: sources, bindings, flag bits and the uniform they share.

use crate::gpu::shader::{Access, Kernel, Literal};
use crate::gpu::uniform::{uniform, UniformLayout};

const SOURCE: &str = concat!(
    include_str!("../../../shaders/matmul.wgsl"),
    include_str!("../../../shaders/flags.wgsl")
);
const TEX_SOURCE: &str = concat!(
    include_str!("../../../shaders/matmul_tex.wgsl"),
    include_str!("../../../shaders/matmul_epilogue.wgsl"),
    include_str!("../../../shaders/flags.wgsl")
);
const STAGED_SOURCE: &str = concat!(
    include_str!("../../../shaders/matmul_staged.wgsl"),
    include_str!("../../../shaders/matmul_epilogue.wgsl"),
    include_str!("../../../shaders/flags.wgsl")
);
const SCALAR_SOURCE: &str = concat!(
    include_str!("../../../shaders/matmul_scalar.wgsl"),
    include_str!("../../../shaders/flags.wgsl")
);

/// Bits of `Params::flags`.
pub(super) mod flag {
    pub const BIAS: u32 = 1 << 0;
    pub const RELU: u32 = 1 << 1;
    pub const ADDEND: u32 = 1 << 2;
    /// Rows of C (and the addend) are whole vec4s: the texture kernel stores four columns.
    pub const VEC4_ROWS: u32 = 1 << 3;
    /// The exact (erf) GELU instead of ReLU; texture kernel only.
    pub const GELU: u32 = 1 << 4;
    /// C is not stored: only the row partials are wanted (texture and staged kernels).
    pub const DISCARD: u32 = 1 << 5;
}
const HOST: &[(&str, u32)] = &[
    ("FLAG_BIAS", flag::BIAS),
    ("FLAG_RELU", flag::RELU),
    ("FLAG_ADDEND", flag::ADDEND),
];
const TEX_HOST: &[(&str, u32)] = &[
    ("FLAG_BIAS", flag::BIAS),
    ("FLAG_RELU", flag::RELU),
    ("FLAG_GELU", flag::GELU),
    ("FLAG_ADDEND", flag::ADDEND),
    ("FLAG_VEC4_ROWS", flag::VEC4_ROWS),
    ("FLAG_DISCARD", flag::DISCARD),
];
const BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];
pub(crate) const LINEAR: Kernel = Kernel {
    name: "matmul",
    source: SOURCE,
    entry: "linear",
    bindings: BINDINGS,
    params: UniformLayout::of::<Params>(),
    host: HOST,
    spec: &[],
};
const TEX_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Texture,
    Access::Texture,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
    Access::Read,
    Access::ReadWrite,
];
pub(crate) const MATMUL_TEX: Kernel = Kernel {
    name: "matmul_tex",
    source: TEX_SOURCE,
    entry: "main",
    bindings: TEX_BINDINGS.split_at(6).0,
    params: UniformLayout::of::<Params>(),
    host: TEX_HOST,
    spec: &[
        ("SHARED", Literal::Bool(false)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(1)),
    ],
};
/// The texture kernels storing C into a texture-only tensor's mirror (C_TEXTURE = 1).
const TEX_TO_TEXTURE_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Texture,
    Access::Texture,
    Access::Read,
    Access::Read,
    Access::TextureStore,
];
pub(crate) const MATMUL_TEX_TO_TEXTURE: Kernel = Kernel {
    name: "matmul_tex_to_texture",
    bindings: TEX_TO_TEXTURE_BINDINGS,
    spec: &[
        ("SHARED", Literal::Bool(false)),
        ("C_TEXTURE", Literal::Bool(true)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(1)),
    ],
    ..MATMUL_TEX
};
pub(crate) const MATMUL_TEX_SG_TO_TEXTURE: Kernel = Kernel {
    name: "matmul_tex_sg_to_texture",
    bindings: TEX_TO_TEXTURE_BINDINGS,
    spec: &[
        ("SHARED", Literal::Bool(true)),
        ("WG_Y", Literal::U32(1)),
        ("C_TEXTURE", Literal::Bool(true)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(1)),
    ],
    ..MATMUL_TEX_SG
};
/// The texture kernel with per-row partial dot products (ROW_PARTIALS = 1, bindings 6 and 7).
pub(crate) const MATMUL_TEX_PARTIALS: Kernel = Kernel {
    name: "matmul_tex_partials",
    source: TEX_SOURCE,
    entry: "main",
    bindings: TEX_BINDINGS,
    params: UniformLayout::of::<Params>(),
    host: TEX_HOST,
    spec: &[
        ("SHARED", Literal::Bool(false)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(true)),
        ("A_PARTS", Literal::U32(1)),
    ],
};
/// The texture kernel with rows of A fetched once per subgroup and broadcast (SHARED = 1).
pub(crate) const MATMUL_TEX_SG: Kernel = Kernel {
    name: "matmul_tex_sg",
    spec: &[
        ("SHARED", Literal::Bool(true)),
        ("WG_Y", Literal::U32(1)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(1)),
    ],
    ..MATMUL_TEX
};
/// The subgroup kernel with per-row partial dot products (ROW_PARTIALS = 1).
pub(crate) const MATMUL_TEX_SG_PARTIALS: Kernel = Kernel {
    name: "matmul_tex_sg_partials",
    spec: &[
        ("SHARED", Literal::Bool(true)),
        ("WG_Y", Literal::U32(1)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(true)),
        ("A_PARTS", Literal::U32(1)),
    ],
    ..MATMUL_TEX_PARTIALS
};
/// The texture kernels over an A split along K into three tensors (A_PARTS = 3): the second and
/// third parts' mirrors take the row-partials bindings 6 and 7.
const TEX_SPLIT_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Texture,
    Access::Texture,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
    Access::Texture,
    Access::Texture,
];
pub(crate) const MATMUL_TEX_SPLIT: Kernel = Kernel {
    name: "matmul_tex_split",
    bindings: TEX_SPLIT_BINDINGS,
    spec: &[
        ("SHARED", Literal::Bool(false)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(3)),
    ],
    ..MATMUL_TEX
};
pub(crate) const MATMUL_TEX_SG_SPLIT: Kernel = Kernel {
    name: "matmul_tex_sg_split",
    bindings: TEX_SPLIT_BINDINGS,
    spec: &[
        ("SHARED", Literal::Bool(true)),
        ("WG_Y", Literal::U32(1)),
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(3)),
    ],
    ..MATMUL_TEX
};
const STAGED_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Texture,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
    Access::Read,
    Access::ReadWrite,
];
/// The workgroup-memory GEMM for GPUs: A from its storage buffer, B through its mirror.
pub(crate) const MATMUL_STAGED: Kernel = Kernel {
    name: "matmul_staged",
    source: STAGED_SOURCE,
    entry: "main",
    bindings: STAGED_BINDINGS.split_at(6).0,
    params: UniformLayout::of::<Params>(),
    host: TEX_HOST,
    spec: &[
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(1)),
    ],
};
/// The staged GEMM with per-row partial dot products (ROW_PARTIALS = 1, bindings 6 and 7).
pub(crate) const MATMUL_STAGED_PARTIALS: Kernel = Kernel {
    name: "matmul_staged_partials",
    source: STAGED_SOURCE,
    entry: "main",
    bindings: STAGED_BINDINGS,
    params: UniformLayout::of::<Params>(),
    host: TEX_HOST,
    spec: &[
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(true)),
        ("A_PARTS", Literal::U32(1)),
    ],
};
/// The staged GEMM over an A split along K into three storage buffers (A_PARTS = 3, bindings
/// 1, 6 and 7).
pub(crate) const MATMUL_STAGED_SPLIT: Kernel = Kernel {
    name: "matmul_staged_split",
    source: STAGED_SOURCE,
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Texture,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::Read,
        Access::Read,
    ],
    params: UniformLayout::of::<Params>(),
    host: TEX_HOST,
    spec: &[
        ("C_TEXTURE", Literal::Bool(false)),
        ("ROW_PARTIALS", Literal::Bool(false)),
        ("A_PARTS", Literal::U32(3)),
    ],
};
pub(crate) const SCALAR: Kernel = Kernel {
    name: "matmul_scalar",
    source: SCALAR_SOURCE,
    entry: "main",
    bindings: BINDINGS,
    params: UniformLayout::of::<Params>(),
    host: HOST,
    spec: &[],
};

uniform! {
    pub(super) struct Params {
        pub(super) m: u32,
        pub(super) n: u32,
        pub(super) k: u32,
        pub(super) flags: u32,
        pub(super) a_stride: u32,
        pub(super) a_offset: u32,
        pub(super) c_stride: u32,
        pub(super) c_offset: u32,
        pub(super) batch: u32,
        pub(super) a_batch: u32,
        pub(super) b_batch: u32,
        pub(super) c_batch: u32,
        pub(super) r_batch: u32,
        pub(super) b_stride: u32,
        pub(super) partial_stride: u32,
        pub(super) k1_start: u32,
        pub(super) k2_start: u32,
        pub(super) a1_stride: u32,
        pub(super) a2_stride: u32,
        pub(super) _pad: u32,
    }
}
