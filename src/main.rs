//! `dsup-wgpu`: plan trajectories for folders of camera frames, inspect adapters and weights,
//! and benchmark the planner.

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
