//! Grouping dispatch timings into stages by label prefix.

use crate::gpu::Timing;

/// Total GPU time and work of the dispatches sharing a label prefix.
#[derive(Clone, Debug, PartialEq)]
pub struct StageTime {
    /// The shared label prefix (see [`Label::prefix`](crate::gpu::Label::prefix)).
    pub name: String,
    /// Summed GPU time, nanoseconds.
    pub nanos: f64,
    /// Summed floating-point operations.
    pub flops: f64,
    /// How many timed dispatches were summed.
    pub dispatches: usize,
}

impl StageTime {
    /// Throughput in GFLOP/s (FLOPs per nanosecond); 0 when no time was measured.
    pub fn gflops(&self) -> f64 {
        if self.nanos > 0.0 {
            self.flops / self.nanos
        } else {
            0.0
        }
    }
}

/// Groups timings by the first `depth` of stage, part and kernel of their labels, in order of
/// first appearance.
pub fn group_by_stage(timings: &[Timing], depth: usize) -> Vec<StageTime> {
    let mut out: Vec<StageTime> = Vec::new();
    for t in timings {
        let name = t.label.prefix(depth);
        match out.iter_mut().find(|s| s.name == name) {
            Some(s) => {
                s.nanos += t.nanos;
                s.flops += t.flops;
                s.dispatches += 1;
            }
            None => out.push(StageTime {
                name,
                nanos: t.nanos,
                flops: t.flops,
                dispatches: 1,
            }),
        }
    }
    out
}

/// A plain-text table: stage, ms, GFLOP/s, share of the total, and with `peak_gflops` (the
/// adapter's f32 peak) each stage's share of that peak.
pub fn format_table(stages: &[StageTime], peak_gflops: Option<f64>) -> String {
    let total: f64 = stages.iter().map(|s| s.nanos).sum();
    let width = stages
        .iter()
        .map(|s| s.name.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let mut out = format!(
        "{:<width$} {:>10} {:>9} {:>7} {:>5}",
        "stage", "ms", "GFLOP/s", "%", "n"
    );
    if peak_gflops.is_some() {
        out += &format!(" {:>8}", "of peak");
    }
    out.push('\n');
    for s in stages {
        out += &format!(
            "{:<width$} {:>10.2} {:>9.2} {:>6.1}% {:>5}",
            s.name,
            s.nanos / 1e6,
            s.gflops(),
            100.0 * s.nanos / total.max(1.0),
            s.dispatches
        );
        if let Some(peak) = peak_gflops.filter(|&p| p > 0.0) {
            out += &format!(" {:>7.1}%", 100.0 * s.gflops() / peak);
        }
        out.push('\n');
    }
    out += &format!("{:<width$} {:>10.2}\n", "total", total / 1e6);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::Label;

    fn t(
        stage: &'static str,
        part: Option<&'static str>,
        kernel: &'static str,
        nanos: f64,
    ) -> Timing {
        Timing {
            label: Label {
                stage: Some(stage.into()),
                part: part.map(Into::into),
                kernel: kernel.into(),
            },
            nanos,
            flops: 2.0 * nanos,
            bytes: 0.0,
        }
    }

    #[test]
    fn groups_by_prefix_in_order() {
        let timings = [
            t("backbone", None, "conv2d", 1.0),
            t("stage1.layer1", Some("ffn"), "matmul", 2.0),
            t("backbone", None, "pool", 3.0),
            t("stage1.layer1", Some("self_attention"), "attention", 4.0),
            t("stage1.layer1", Some("ffn"), "layernorm", 5.0),
        ];
        let one = group_by_stage(&timings, 1);
        assert_eq!(one.len(), 2);
        assert_eq!(
            (one[0].name.as_str(), one[0].nanos, one[0].dispatches),
            ("backbone", 4.0, 2)
        );
        assert_eq!(one[1].nanos, 11.0);
        let two = group_by_stage(&timings, 2);
        let names: Vec<&str> = two.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "backbone/conv2d",
                "stage1.layer1/ffn",
                "backbone/pool",
                "stage1.layer1/self_attention"
            ]
        );
        assert_eq!(two[1].nanos, 7.0);
        assert!(format_table(&one, None).contains("total"));
        let with_peak = format_table(&one, Some(1000.0));
        assert!(with_peak.contains("of peak"), "{with_peak}");
    }
}
