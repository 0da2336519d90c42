//! Kernel choices measured on the adapter: for every shape the engine's [`TuneTable`](crate::gpu::autotune::TuneTable) was asked
//! about and had no answer for, a handful of candidates chosen by rules for the engine's adapter
//! class ([`Tiles::candidates`](crate::kernels::matmul::Tiles::candidates),
//! [`AttentionTiles::candidates`](crate::kernels::attention::AttentionTiles::candidates),
//! [`AttentionBackward::candidates`](crate::kernels::attention::AttentionBackward::candidates)), each
//! timed on the shape itself; the fastest goes into the table,
//! which is then saved. Every candidate computes the same result (the tests check each against
//! a CPU reference), so a choice changes speed, not results beyond rounding order.

mod attention;
mod attention_backward;
mod gemm;

use std::time::Instant;

use crate::error::Result;
use crate::gpu::{encode, Dispatch, Engine, Profiler, TileChoice, TuneShape};

/// A shape's candidates and, where there is more than one, each one's time in milliseconds.
type Timed = (Vec<TileChoice>, Vec<(TileChoice, f64)>);

/// One shape's measurement: every candidate's best time of three, in milliseconds, and the
/// winner (now in the table).
#[derive(Clone, Debug)]
pub struct Measured {
    /// The shape measured.
    pub shape: TuneShape,
    /// Each candidate and its time.
    pub times: Vec<(TileChoice, f64)>,
    /// The fastest candidate; `None` where the measurement failed (the rules then decide).
    pub chosen: Option<TileChoice>,
    /// Why the measurement failed.
    pub error: Option<String>,
}

/// Measures every shape the engine's table was asked for and had no choice for, stores the
/// winners and saves the table. Returns what was measured (nothing without a table). A shape
/// whose measurement fails keeps the built-in rules and is reported, not fatal: the model
/// still loads.
pub fn measure_missing(engine: &Engine) -> Result<Vec<Measured>> {
    let Some(table) = engine.autotune() else {
        return Ok(Vec::new());
    };
    let mut done = Vec::new();
    for shape in table.take_missing() {
        let measured = match &shape {
            TuneShape::Gemm(g) => gemm::measure(engine, g),
            TuneShape::Attention(a) => attention::measure(engine, a),
            TuneShape::AttentionBackward(a) => attention_backward::measure(engine, a),
        };
        let (candidates, times) = match measured {
            Ok(m) => m,
            Err(e) => {
                table.note_failure(&shape, e.to_string());
                done.push(Measured {
                    shape,
                    times: Vec::new(),
                    chosen: None,
                    error: Some(e.to_string()),
                });
                continue;
            }
        };
        let chosen = times
            .iter()
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .map_or(candidates[0], |&(c, _)| c);
        table.set_choice(&shape, chosen, times.clone());
        done.push(Measured {
            shape,
            times,
            chosen: Some(chosen),
            error: None,
        });
    }
    if !done.is_empty() {
        table.save()?;
    }
    Ok(done)
}

/// Best of three runs of `d`, after one that compiles it (a software adapter's JIT runs at the
/// first dispatch).
fn best_of_three(engine: &Engine, d: &Dispatch) -> Result<f64> {
    engine.run(&[d])?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        best = best.min(time_ms(engine, d)?);
    }
    Ok(best)
}

/// GPU time of one dispatch from timestamp queries where the adapter has them, else the wall
/// clock around its submit and wait.
fn time_ms(engine: &Engine, d: &Dispatch) -> Result<f64> {
    if let Some(mut prof) = Profiler::new(engine, 1) {
        let mut enc = engine.device().create_command_encoder(&Default::default());
        encode(engine, &mut enc, [d], Some(&mut prof))?;
        engine.queue().submit([enc.finish()]);
        return Ok(prof.finish(engine)?.iter().map(|t| t.nanos).sum::<f64>() / 1e6);
    }
    let start = Instant::now();
    engine.run(&[d])?;
    Ok(start.elapsed().as_secs_f64() * 1e3)
}
