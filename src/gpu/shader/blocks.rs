//! The preprocessor's block lines: `// unroll i < N` repeats its lines for each `i`, `// if
//! NAME` / `// else` / `// end if` keeps one branch (see the `shader` module's documentation).
//! Bounds and conditions are the shader's constants after specialisation.

/// The constants a shader's `// if` lines test, each once, in order of first use.
pub fn conditions(source: &'static str) -> Vec<&'static str> {
    let mut names = Vec::new();
    for line in source.lines() {
        if let Some(c) = line.trim().strip_prefix("// if ") {
            let name = c.trim().trim_start_matches('!').trim();
            if !names.contains(&name) {
                names.push(name);
            }
        }
    }
    names
}

/// Integer and bool (as 1 and 0) constants declared as `const NAME: u32 = <value>;` (or `bool`),
/// where the value is a literal (`8u`, `true`) or one binary operation on literals and earlier
/// constants (`TN / 4u`, `PARTS - 1u`).
fn constants(source: &str) -> Vec<(String, usize)> {
    let mut known: Vec<(String, usize)> = Vec::new();
    for line in source.lines() {
        let Some(decl) = line.trim().strip_prefix("const ") else {
            continue;
        };
        let Some((name, rest)) = decl.split_once(':') else {
            continue;
        };
        let Some((_, value)) = rest.split_once('=') else {
            continue;
        };
        let expr = value.split(';').next().unwrap_or("").trim();
        let term = |t: &str| -> Option<usize> {
            let t = t.trim();
            match t {
                "true" => Some(1),
                "false" => Some(0),
                _ => t
                    .trim_end_matches('u')
                    .parse()
                    .ok()
                    .or_else(|| known.iter().find(|(n, _)| n == t).map(|(_, v)| *v)),
            }
        };
        let parts: Vec<&str> = expr.split_whitespace().collect();
        let v = match parts[..] {
            [a] => term(a),
            [a, "/", b] => term(a).zip(term(b)).and_then(|(a, b)| a.checked_div(b)),
            [a, "*", b] => term(a).zip(term(b)).map(|(a, b)| a * b),
            [a, "+", b] => term(a).zip(term(b)).map(|(a, b)| a + b),
            [a, "-", b] => term(a).zip(term(b)).and_then(|(a, b)| a.checked_sub(b)),
            _ => None,
        };
        if let Some(v) = v {
            known.push((name.trim().to_string(), v));
        }
    }
    known
}

/// Expands the `// unroll` and `// if` blocks of `source`, whose `// spec` constants are
/// already substituted.
pub(super) fn expand_blocks(kernel: &str, source: &str) -> Result<String, String> {
    let consts = constants(source);
    let lines: Vec<&str> = source.lines().collect();
    let mut out = String::with_capacity(source.len() * 2);
    let mut at = 0;
    match expand_block(kernel, &lines, &mut at, &consts, &[], &mut out)? {
        Closer::End => Ok(out),
        closer => Err(format!(
            "kernel '{kernel}': {} without its opening line",
            closer.line()
        )),
    }
}

/// The line that ended a block.
#[derive(Copy, Clone, PartialEq, Eq, Debug)]
enum Closer {
    End,
    EndUnroll,
    Else,
    EndIf,
}

impl Closer {
    fn line(self) -> &'static str {
        match self {
            Closer::End => "the end of the shader",
            Closer::EndUnroll => "`// end unroll`",
            Closer::Else => "`// else`",
            Closer::EndIf => "`// end if`",
        }
    }
}

/// Expands lines from `*at` until a closing line (`// end unroll`, `// else`, `// end if`) or
/// the end of the source, and says which it was; the caller checks it is the one it opened.
fn expand_block(
    kernel: &str,
    lines: &[&str],
    at: &mut usize,
    consts: &[(String, usize)],
    bound: &[(String, usize)],
    out: &mut String,
) -> Result<Closer, String> {
    let expect = |got: Closer, want: Closer, opening: &str| {
        if got == want {
            Ok(())
        } else {
            Err(format!(
                "kernel '{kernel}': `{opening}` is closed by {}, not {}",
                got.line(),
                want.line()
            ))
        }
    };
    while *at < lines.len() {
        let line = lines[*at];
        let t = line.trim();
        *at += 1;
        match t {
            "// end unroll" => return Ok(Closer::EndUnroll),
            "// else" => return Ok(Closer::Else),
            "// end if" => return Ok(Closer::EndIf),
            _ => {}
        }
        if let Some(head) = t.strip_prefix("// unroll ") {
            let (var, limit) = head
                .split_once('<')
                .map(|(v, l)| (v.trim().to_string(), l.trim()))
                .ok_or_else(|| {
                    format!("kernel '{kernel}': expected `// unroll i < N`, got `{t}`")
                })?;
            let n = match limit.parse::<usize>() {
                Ok(n) => n,
                Err(_) => constant(consts, limit).ok_or_else(|| {
                    format!("kernel '{kernel}': unroll bound `{limit}` is not a u32 constant")
                })?,
            };
            let start = *at;
            // With no repetition the body is still read, to find (and check) its end.
            for v in 0..n.max(1) {
                *at = start;
                let mut inner = bound.to_vec();
                inner.push((var.clone(), v));
                let mut sink = String::new();
                let target = if n == 0 { &mut sink } else { &mut *out };
                let closer = expand_block(kernel, lines, at, consts, &inner, target)?;
                expect(closer, Closer::EndUnroll, t)?;
            }
            continue;
        }
        if let Some(condition) = t.strip_prefix("// if ") {
            let (negated, name) = match condition.trim().strip_prefix('!') {
                Some(name) => (true, name.trim()),
                None => (false, condition.trim()),
            };
            let value = constant(consts, name)
                .ok_or_else(|| format!("kernel '{kernel}': `{t}` names no bool or u32 constant"))?;
            // Both branches are read (and checked); the one the condition picks is kept.
            let mut branches = [String::new(), String::new()];
            let mut closer = expand_block(kernel, lines, at, consts, bound, &mut branches[0])?;
            if closer == Closer::Else {
                closer = expand_block(kernel, lines, at, consts, bound, &mut branches[1])?;
            }
            expect(closer, Closer::EndIf, t)?;
            out.push_str(&branches[usize::from((value != 0) == negated)]);
            continue;
        }
        let mut text = line.to_string();
        for (var, v) in bound {
            text = text.replace(&format!("{{{var}}}"), &v.to_string());
        }
        out.push_str(&text);
        out.push('\n');
    }
    Ok(Closer::End)
}

fn constant(consts: &[(String, usize)], name: &str) -> Option<usize> {
    consts.iter().find(|(c, _)| c == name).map(|(_, v)| *v)
}

#[cfg(test)]
mod tests {
    use crate::gpu::shader::{specialise_source, Spec};

    #[test]
    fn unrolls_nested_blocks_with_specialised_bounds() {
        let src = "const TM: u32 = 2u; // spec\n// unroll i < TM\n// unroll j < 2\nc{i}_{j} += x{i};\n// end unroll\n// end unroll\n";
        let out = specialise_source("t", src, &Spec::new().with("TM", 3u32)).unwrap();
        let body: Vec<&str> = out.lines().skip(1).collect();
        assert_eq!(
            body,
            [
                "c0_0 += x0;",
                "c0_1 += x0;",
                "c1_0 += x1;",
                "c1_1 += x1;",
                "c2_0 += x2;",
                "c2_1 += x2;"
            ]
        );
        assert!(specialise_source("t", "// unroll i < 2\nx;\n", &Spec::new()).is_err());
        assert!(
            specialise_source("t", "// unroll i < NOPE\n// end unroll\n", &Spec::new()).is_err()
        );
    }

    #[test]
    fn conditionals_keep_one_branch() {
        let src = "const A: bool = false; // spec\nconst N: u32 = 2u;\n// if A\na;\n// else\nnot_a;\n// end if\n// unroll i < N\n// if !A\nx{i};\n// end if\n// end unroll\n";
        let body = |spec: &Spec| -> Vec<String> {
            let out = specialise_source("t", src, spec).unwrap();
            out.lines().skip(2).map(str::to_string).collect()
        };
        assert_eq!(body(&Spec::new()), ["not_a;", "x0;", "x1;"]);
        assert_eq!(body(&Spec::new().with("A", true)), ["a;"]);
        let nested = "const A: bool = true;\nconst B: u32 = 0u;\n// if A\n// if B\nab;\n// else\nanb;\n// end if\n// end if\n";
        let out = specialise_source("t", nested, &Spec::new()).unwrap();
        assert_eq!(out.lines().skip(2).collect::<Vec<_>>(), ["anb;"]);
        for broken in [
            "// if A\nx;\n",
            "const A: bool = true;\n// if A\nx;\n",
            "const A: bool = true;\n// if A\n// end unroll\n",
            "const A: bool = true;\n// unroll i < 2\n// end if\n",
            "const A: bool = true;\n// if A\n// else\n// else\n// end if\n",
            "const A: bool = true;\n// end if\n",
            "const A: bool = true;\n// else\n",
        ] {
            assert!(
                specialise_source("t", broken, &Spec::new()).is_err(),
                "{broken:?}"
            );
        }
    }
}
