use dsup_wgpu::kernels::tokens::{Tokens, TokensIo};

use crate::common::{assert_close, engine, Rng};

#[test]
fn class_token_first_then_patches_plus_positions() {
    let e = engine();
    for (seed, &(batch, patches, width)) in [(1, 1, 4), (3, 64, 128), (2, 7, 12)].iter().enumerate()
    {
        let mut rng = Rng::new(700 + seed as u64);
        let p = rng.vec(batch * patches * width, -2.0, 2.0);
        let cls = rng.vec(width, -1.0, 1.0);
        let pos = rng.vec((patches + 1) * width, -1.0, 1.0);
        let t = |name: &str, v: &[f32]| e.upload_f32(name, v, &[v.len()]).unwrap();
        let (tp, tc, tpos) = (t("p", &p), t("cls", &cls), t("pos", &pos));
        let out = e.tensor("tokens", &[batch, patches + 1, width]).unwrap();
        let k = Tokens {
            batch,
            patches,
            width,
        };
        let io = TokensIo {
            patches: &tp,
            cls: &tc,
            pos: &tpos,
            tokens: &out,
        };
        e.run(&[&k.build(e, io).unwrap()]).unwrap();
        let mut want = Vec::new();
        for b in 0..batch {
            for r in 0..=patches {
                for c in 0..width {
                    let x = if r == 0 {
                        cls[c]
                    } else {
                        p[(b * patches + r - 1) * width + c]
                    };
                    want.push(x + pos[r * width + c]);
                }
            }
        }
        assert_close("tokens", &e.read_f32(&out).unwrap(), &want, 0.0, 0.0);
    }
}
