//! The GEMMs' tile policy per adapter class: register tiles, and whether (and how deep) a
//! product stages through workgroup memory.

use super::BLayout;
use crate::gpu::shader::Spec;
use crate::gpu::{AdapterClass, Engine};

/// Register tile per invocation and workgroup shape.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Tiles {
    /// Output rows each invocation computes.
    pub tm: u32,
    /// Output columns each invocation computes (a multiple of 4 for the vec4 kernels).
    pub tn: u32,
    /// Invocations per workgroup along the columns of C.
    pub wg_x: u32,
    /// Invocations per workgroup along the rows of C.
    pub wg_y: u32,
}

impl Tiles {
    /// Tiles for an `m x n` output. Software rasterisers reward many outputs per invocation,
    /// but LLVM's compile time grows faster than the tile: on lavapipe (one core, the texture
    /// kernel at 2048x1024x256) 8x8 ran 5.2 GFLOP/s after 1.3 s of JIT, 16x8 6.4 after 3.2 s,
    /// 16x16 7.7 after 8.9 s. On two cores 16x16 beat 16x8 at every full-size shape (GFLOP/s:
    /// heads 2048x9216x256 15.2 vs 13.0, imitation 2730x1024x1024 17.7 vs 14.6, FFN
    /// 8192x1024x256 15.1 vs 13.4 and 8192x256x1024 18.2 vs 14.8), and so did the batched
    /// Winograd GEMMs of the backbone's later stages (as one 9216x256x256 product 16.0 vs 13.5,
    /// 2304x512x512 17.3 vs 14.4; 8x8 gave 11.2 and 11.6), so
    /// outputs of 2^20 elements or more, all problems of a batch counted, take it (the JIT is
    /// paid once; Mesa's shader cache keeps it) when N fills the workgroup's 8 x 16 columns (at
    /// N = 64, 16x16 ran 5.0 against 9.5 for 16x8); small outputs (tests, the demo model) get
    /// 8x8, which compiles fastest. On GPUs the tiles are the staged kernel's (see
    /// [`Staging`]). `m` counts the rows of every problem.
    /// Software adapters other than llvmpipe keep at most 8 rows per invocation: on SwiftShader
    /// (Chromium's, through Vulkan) the demo model loaded in 8.8-9.1 s with that cap against
    /// 15.4-16.2 s without, most of it compiling the 16-row variants, at the same time per
    /// frame (1.09-1.28 s against 1.24-1.25 s).
    ///
    /// Where the tuning shares operand fetches across subgroups of `s` lanes
    /// ([`Tuning::subgroup_operands`](crate::gpu::Tuning::subgroup_operands), llvmpipe), a
    /// workgroup is one subgroup over 8 columns per invocation and 32, 16 or 8 rows (for the
    /// same three output sizes; at least one row per lane, a multiple of the subgroup). On two
    /// cores 32 rows by 8 so beat the plain 16 x 16 tile at the full-size shapes tried (GFLOP/s:
    /// 8192x1024x256 15.6-15.9 vs 12.5-12.9 in alternating runs, 8192x256x1024 28.7 vs 14.5,
    /// 9216x256x256 15.8 vs 13.3, 2304x512x512 18.6 vs 14.5) and the plain 16 x 8 at the
    /// narrower Winograd GEMMs (36864x128x128 19.1-24.4 vs 16.6, 9216x256x256 16.7-27.8 vs
    /// 14.1-19.2), and tied at K = 64 (8.9-9.6 vs 8.9-12.8). Those rows amortised sampled
    /// texel fetches; with mirrors read as storage textures (`Tuning::storage_mirrors`), whose
    /// loads cost a quarter as much, 16 rows beat 32 at every one of those shapes (GFLOP/s,
    /// two runs each: 8192x1024x256 42.3 / 42.9 vs 35.4 / 35.0, 8192x256x1024 51.8 / 53.3 vs
    /// 48.0 / 48.2, 9216x256x256 45.7 / 45.3 vs 34.1 / 36.6, 36864x128x128 34.0 / 33.2 vs
    /// 30.3 / 30.3, 2304x512x512 54.0 / 53.9 vs 42.8 / 44.7, 147456x64x64 22.9 / 23.5 vs
    /// 19.1 / 20.6; 8 rows: 39.3, 48.9, 39.7, 30.0, 46.0, 22.7).
    pub fn for_problem(engine: &Engine, layout: BLayout, m: usize, n: usize) -> Self {
        let tuning = engine.tuning();
        let class = tuning.class;
        let lanes = tuning.subgroup_operands;
        if lanes > 0 && layout == BLayout::RowMajor && n > 4 {
            let most = if tuning.storage_mirrors { 16 } else { 32 };
            let rows: u32 = match m * n {
                s if s >= 1 << 20 => most,
                s if s >= 1 << 17 => 16,
                _ => 8,
            };
            return Self {
                tm: rows.max(lanes).next_multiple_of(lanes),
                tn: 8,
                wg_x: lanes,
                wg_y: 1,
            };
        }
        let tiles = Self::for_software_or_gpu(class.is_software(), layout, m, n);
        if class == AdapterClass::Software {
            return Self {
                tm: tiles.tm.min(8),
                ..tiles
            };
        }
        tiles
    }

    fn for_software_or_gpu(software: bool, layout: BLayout, m: usize, n: usize) -> Self {
        let tiles = |tm, tn, wg_x, wg_y| Self { tm, tn, wg_x, wg_y };
        match (software, layout) {
            (true, BLayout::RowMajor) if n <= 4 => tiles(16, 4, 1, 32),
            (true, BLayout::RowMajor) if m * n >= 1 << 20 && n >= 128 => tiles(16, 16, 8, 4),
            (true, BLayout::RowMajor) if m * n >= 1 << 17 => tiles(16, 8, 8, 4),
            (true, BLayout::RowMajor) => tiles(8, 8, 8, 4),
            (true, BLayout::Transposed) => tiles(8, 4, 8, 4),
            // 128 x 128 outputs per workgroup of 256 where the output is large enough to
            // fill a GPU with them, else 64 x 64. Not measured on a GPU yet.
            (false, _) if m * n >= 1 << 22 && n >= 128 => tiles(8, 8, 16, 16),
            (false, _) => tiles(4, 4, 16, 16),
        }
    }

    /// The subgroup size when these tiles run the kernels that fetch rows of A (input pixels)
    /// once per subgroup (`matmul_tex.wgsl`, `conv2d.wgsl` with SHARED): the tuning shares
    /// operands, the workgroup is one row of whole subgroups and each invocation's rows are a
    /// multiple of the subgroup.
    pub fn subgroup_rows(self, engine: &Engine) -> Option<u32> {
        let lanes = engine.tuning().subgroup_operands;
        (lanes > 0
            && self.wg_y == 1
            && self.wg_x.is_multiple_of(lanes)
            && self.tm.is_multiple_of(lanes))
        .then_some(lanes)
    }

    pub(super) fn spec(self) -> Spec {
        Spec::new()
            .with("TM", self.tm)
            .with("TN", self.tn)
            .with("WG_X", self.wg_x)
            .with("WG_Y", self.wg_y)
    }

    /// The register-tile GEMM's and conv's specialisation: `lanes` share each fetch of A or of
    /// the input (1: none).
    pub(crate) fn register_spec(self, lanes: u32) -> Spec {
        self.tex_spec()
            .with("SG", lanes)
            .with("TMS", self.tm / lanes)
    }

    pub(crate) fn tex_spec(self) -> Spec {
        Spec::new()
            .with("TM", self.tm)
            .with("TN4", self.tn / 4)
            .with("WG_X", self.wg_x)
            .with("WG_Y", self.wg_y)
    }
}

/// Whether a product stages its operands through workgroup memory
/// (`shaders/matmul_staged.wgsl`) or keeps register tiles over texture mirrors.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum Staging {
    /// What the engine's [`Tuning`](crate::gpu::Tuning) picks: staged on GPUs, whenever the
    /// product is vec4-aligned with a row-major B and A has a storage buffer within the
    /// binding limit.
    #[default]
    Auto,
    /// Register tiles over texture mirrors (`shaders/matmul_tex.wgsl`).
    Registers,
    /// Workgroup-memory tiles of `bk4` vec4s of K per step; `f16` holds and multiplies them in
    /// f16 (needs SHADER_F16), with f32 running sums.
    Workgroup {
        /// vec4s of K staged per step.
        bk4: u32,
        /// Stage and multiply in f16.
        f16: bool,
    },
}

impl Staging {
    /// vec4s of K per step for `tiles`: 4, 2 or 1, the most that keeps the two f32 tiles within
    /// 8 KiB together, half the portable workgroup memory, so that a GPU core can hold two
    /// workgroups.
    pub fn depth_for(tiles: Tiles) -> u32 {
        let bytes_per_k4 = (tiles.tm * tiles.wg_y + tiles.tn * tiles.wg_x) * 16;
        [4, 2, 1]
            .into_iter()
            .find(|d| d * bytes_per_k4 <= 8192)
            .unwrap_or(1)
    }
}
