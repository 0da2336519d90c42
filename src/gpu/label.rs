//! Where a dispatch belongs, for profiles: the plan stage, the part of a layer, the kernel.

use std::borrow::Cow;
use std::fmt;

/// `stage / part / kernel`, e.g. `stage1.layer1 / self_attention / attention`. Wrappers set the
/// kernel; the code that places a dispatch in a layer or a stage sets the rest.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct Label {
    /// The plan stage (e.g. `backbone`), if the dispatch was placed in one.
    pub stage: Option<Cow<'static, str>>,
    /// The part of a layer (e.g. `self_attention`), if the dispatch was placed in one.
    pub part: Option<Cow<'static, str>>,
    /// The kernel's name, always set.
    pub kernel: Cow<'static, str>,
}

impl Label {
    /// A label naming only the kernel, with no stage or part yet.
    pub fn kernel(kernel: impl Into<Cow<'static, str>>) -> Self {
        Self {
            kernel: kernel.into(),
            ..Self::default()
        }
    }

    /// The first `depth` of stage, part and kernel (those that are set), joined by `/`: the
    /// key a profile groups by.
    pub fn prefix(&self, depth: usize) -> String {
        let parts: Vec<&str> = [self.stage.as_deref(), self.part.as_deref()]
            .into_iter()
            .flatten()
            .chain(std::iter::once(self.kernel.as_ref()))
            .take(depth.max(1))
            .collect();
        parts.join("/")
    }
}

impl fmt::Display for Label {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.prefix(3))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_skip_what_is_unset() {
        let mut l = Label::kernel("matmul_tex");
        assert_eq!(l.prefix(2), "matmul_tex");
        l.stage = Some("backbone".into());
        assert_eq!(l.prefix(1), "backbone");
        assert_eq!(l.prefix(2), "backbone/matmul_tex");
        l.part = Some("ffn".into());
        assert_eq!(l.prefix(2), "backbone/ffn");
        assert_eq!(l.to_string(), "backbone/ffn/matmul_tex");
    }
}
