//! Kernel descriptions and the specialisation preprocessor.
//!
//! WGSL `override` constants cannot size function-local arrays, and register tiles are exactly such
//! arrays, so specialisation is textual: a line of the form
//!
//! ```text
//! const TM: u32 = 4u; // spec
//! ```
//!
//! keeps its declaration, and its value is replaced when a specialisation names `TM`. Every shader
//! file is therefore valid WGSL on its own (with the default values), which is what the naga test
//! validates, and every variant a wrapper builds is valid by the same rules.

use std::fmt::Write as _;

/// How a kernel uses one binding of bind group 0; the index in [`Kernel::bindings`] is the
/// `@binding` number.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Access {
    Uniform,
    Read,
    ReadWrite,
}

/// A compute entry point in one of the `.wgsl` files under `shaders/`.
#[derive(Copy, Clone, Debug)]
pub struct Kernel {
    pub name: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
    pub bindings: &'static [Access],
}

/// Values substituted for `// spec` constants. Kept sorted so equal sets give equal cache keys.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Spec(Vec<(&'static str, String)>);

impl Spec {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(mut self, name: &'static str, value: impl SpecValue) -> Self {
        let text = value.wgsl();
        match self.0.binary_search_by(|(n, _)| n.cmp(&name)) {
            Ok(i) => self.0[i].1 = text,
            Err(i) => self.0.insert(i, (name, text)),
        }
        self
    }

    pub fn entries(&self) -> impl Iterator<Item = (&'static str, &str)> {
        self.0.iter().map(|(n, v)| (*n, v.as_str()))
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

pub trait SpecValue {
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

/// Applies `spec` to `source`. Fails if a named constant is not a `// spec` line of the shader,
/// so a typo cannot silently leave the default in place.
pub fn specialise(kernel: &str, source: &str, spec: &Spec) -> Result<String, String> {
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
    Ok(out)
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
        let out = specialise("t", src, &Spec::new().with("TM", 8u32).with("OK", true)).unwrap();
        assert_eq!(
            out,
            "const TM: u32 = 8u; // spec\n  const OK: bool = true; // spec\nconst X = 1u;\n"
        );
    }

    #[test]
    fn unknown_constant_is_an_error() {
        let err = specialise(
            "t",
            "const TM: u32 = 4u; // spec\n",
            &Spec::new().with("TN", 2u32),
        );
        assert!(err.unwrap_err().contains("'TN'"));
    }
}
