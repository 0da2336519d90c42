//! Arguments shared by several commands: the device, the model, value enums.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use dsup_wgpu::gpu::{default_cache_dir, AutotuneMode};
use dsup_wgpu::io::output::MadeBy;
use dsup_wgpu::io::sink::RecordShape;
use dsup_wgpu::model::config::resolve_config;
use dsup_wgpu::model::weights::WeightFile;
use dsup_wgpu::model::{Overrides, Planner, PlannerOptions, StatusCheck};
use dsup_wgpu::{AdapterClass, BackendChoice, Engine, EngineOptions, Precision, Size};

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum BackendArg {
    /// WGPU_BACKEND if set, else every backend wgpu was built with.
    Auto,
    Vulkan,
    Metal,
    Dx12,
    Gl,
}

impl From<BackendArg> for BackendChoice {
    fn from(b: BackendArg) -> Self {
        match b {
            BackendArg::Auto => BackendChoice::Auto,
            BackendArg::Vulkan => BackendChoice::Vulkan,
            BackendArg::Metal => BackendChoice::Metal,
            BackendArg::Dx12 => BackendChoice::Dx12,
            BackendArg::Gl => BackendChoice::Gl,
        }
    }
}

#[derive(Args)]
pub struct DeviceArgs {
    /// Graphics API (auto honours WGPU_BACKEND).
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendArg,
    /// Case-insensitive substring of the adapter name (default: WGPU_ADAPTER_NAME).
    #[arg(long)]
    pub adapter: Option<String>,
    /// Do not read or write the persisted pipeline cache (default folder: $DSUP_WGPU_CACHE_DIR,
    /// else $XDG_CACHE_HOME/dsup-wgpu, else ~/.cache/dsup-wgpu).
    #[arg(long)]
    pub no_pipeline_cache: bool,
    /// Tune the kernels for this adapter class instead of the adapter's own: llvmpipe,
    /// software or gpu (the GPU kernels also run, slowly, on lavapipe).
    #[arg(long, value_name = "CLASS")]
    pub tuning: Option<AdapterClass>,
    /// Measured tile choices, kept beside the pipeline cache: auto measures the shapes a model
    /// needs on its first load on a hardware GPU and reuses them later (on a software adapter
    /// it only reuses what `dsup-wgpu tune` measured); off uses the built-in rules.
    #[arg(long, value_enum, default_value = "auto")]
    pub autotune: AutotuneArg,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum AutotuneArg {
    Auto,
    Off,
    Reuse,
    Measure,
}

impl DeviceArgs {
    pub fn engine(&self) -> anyhow::Result<Engine> {
        let engine = Engine::new(&EngineOptions {
            backend: self.backend.into(),
            adapter_name: self.adapter.clone(),
            pipeline_cache_dir: if self.no_pipeline_cache {
                None
            } else {
                default_cache_dir()
            },
            tuning: self.tuning,
            autotune: AutotuneMode::Off,
        })?;
        let mode = match self.autotune {
            AutotuneArg::Auto => AutotuneMode::for_adapter(engine.is_software()),
            AutotuneArg::Off => AutotuneMode::Off,
            AutotuneArg::Reuse => AutotuneMode::Reuse,
            AutotuneArg::Measure => AutotuneMode::Measure,
        };
        let engine = self.with_autotune(engine, mode)?;
        if engine.is_software() {
            eprintln!(
                "note: running on the software adapter {} (no hardware GPU found or chosen); expect seconds per frame",
                engine.adapter_description()
            );
            if engine.adapter_description().contains("llvmpipe") {
                eprintln!(
                    "note: llvmpipe's vector width: {}",
                    dsup_wgpu::gpu::choose_software_vectors()
                );
            }
        }
        Ok(engine)
    }

    /// `engine` with measured tile choices in `mode`, kept in the cache folder (in memory only
    /// with --no-pipeline-cache).
    pub fn with_autotune(&self, engine: Engine, mode: AutotuneMode) -> anyhow::Result<Engine> {
        let dir = (!self.no_pipeline_cache).then(default_cache_dir).flatten();
        Ok(engine.with_autotune(mode, dir.as_deref())?)
    }
}

#[derive(Copy, Clone, ValueEnum)]
pub enum PrecisionArg {
    F32,
    F16,
    /// f16 weights, and f16 multiplies in the GEMMs on GPUs with SHADER_F16.
    F16Arithmetic,
}

#[derive(Args)]
pub struct ModelArgs {
    /// Weight file (.safetensors); default: the demo model in weights/ (trained on synthetic roads).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Backbone input size, WxH (default: from the weight file).
    #[arg(long, value_parser = parse_size)]
    pub image_size: Option<Size>,
    /// Candidates kept for refinement (default: from the weight file).
    #[arg(long)]
    pub topk: Option<usize>,
    /// Frames planned per GPU submit.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Storage of the GEMM, conv and attention weights; arithmetic is f32 except with
    /// f16-arithmetic on a GPU with SHADER_F16 (its GEMMs then multiply in f16, f32 sums).
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
    /// Plan frames whose driving command is not one-hot (research use).
    #[arg(long)]
    pub allow_any_command: bool,
    /// Plan frames whose speed or acceleration is beyond physical bounds (70 m/s, 30 m/s²).
    #[arg(long)]
    pub no_status_check: bool,
}

impl ModelArgs {
    pub fn precision_name(&self) -> &'static str {
        match self.precision {
            PrecisionArg::F32 => "f32",
            PrecisionArg::F16 => "f16",
            PrecisionArg::F16Arithmetic => "f16-arithmetic",
        }
    }

    pub fn weights_path(&self) -> PathBuf {
        self.weights.clone().unwrap_or_else(default_weights)
    }

    fn overrides(&self) -> Overrides {
        Overrides {
            image_size: self.image_size,
            top_k: self.topk,
            ..Default::default()
        }
    }

    /// What this model's planned records look like and what made them, from the weight file
    /// alone (no device needed): what a resumed output's records must match.
    pub fn record_shape(&self, input: String, with_top_k: bool) -> anyhow::Result<RecordShape> {
        let file = WeightFile::open(&self.weights_path())?;
        let config = resolve_config(&file, &self.overrides())?;
        Ok(RecordShape {
            poses: config.poses,
            vocabulary: config.vocab_size,
            made_by: MadeBy {
                weights: file.content_hash(),
                image_size: config.image_size(),
                top_k: config.top_k,
                precision: self.precision_name().into(),
                input,
                with_top_k,
            },
        })
    }

    pub fn load(&self, engine: &Engine) -> anyhow::Result<Planner> {
        let path = self.weights_path();
        let opts = PlannerOptions {
            batch: self.batch,
            overrides: self.overrides(),
            precision: match self.precision {
                PrecisionArg::F32 => Precision::F32,
                PrecisionArg::F16 => Precision::F16,
                PrecisionArg::F16Arithmetic => Precision::F16Arithmetic,
            },
            status_check: StatusCheck {
                one_hot: !self.allow_any_command,
                physical: !self.no_status_check,
            },
            ..Default::default()
        };
        let planner =
            super::loading::with_progress(engine, &path, || Planner::load(engine, &path, &opts))?;
        if let Err(e) = engine.save_pipeline_cache() {
            eprintln!("warning: {e}");
        }
        Ok(planner)
    }
}

pub fn default_weights() -> PathBuf {
    let local = PathBuf::from("weights/demo.safetensors");
    if local.is_file() {
        local
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors")
    }
}

pub fn parse_size(s: &str) -> Result<Size, String> {
    s.parse().map_err(|_| format!("'{s}' is not WxH"))
}

#[derive(Copy, Clone, ValueEnum)]
pub enum FormatArg {
    Jsonl,
    Csv,
}
