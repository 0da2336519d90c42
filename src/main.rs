//! `dsup-wgpu`: plan trajectories for folders of camera frames, inspect adapters and weights,
//! and benchmark the planner.

mod cli;

fn main() -> std::process::ExitCode {
    // Before any thread exists: it may write the environment llvmpipe reads when it loads.
    dsup_wgpu::gpu::choose_software_vectors();
    cli::main()
}
