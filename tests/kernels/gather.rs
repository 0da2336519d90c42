use dsup_wgpu::kernels::gather::{Gather, GatherIo};

use crate::common::{assert_close, engine, Rng};

#[test]
fn gathers_rows_by_index() {
    let e = engine();
    let mut rng = Rng::new(1);
    for &(rows, row_len, src_rows, batch, shared) in &[
        (1, 4, 1, 1, false),
        (256, 256, 8192, 2, false),
        (256, 120, 8192, 2, true),
        (7, 12, 13, 3, false),
    ] {
        let src_batch = if shared { 0 } else { src_rows * row_len };
        let src = rng.vec(
            src_rows * row_len * if shared { 1 } else { batch },
            -1.0,
            1.0,
        );
        let idx: Vec<u32> = (0..rows * batch)
            .map(|_| rng.below(src_rows) as u32)
            .collect();
        let ts = e.upload_f32("src", &src, &[src.len()]).unwrap();
        let ti = e.upload_u32("idx", &idx, &[idx.len()]).unwrap();
        let td = e.tensor("dst", &[batch * rows * row_len]).unwrap();
        let g = Gather {
            rows,
            row_len,
            src_rows,
            batch,
            src_batch,
        };
        let io = GatherIo {
            src: &ts,
            indices: &ti,
            dst: &td,
        };
        e.run(&[&g.build(e, io).unwrap()]).unwrap();
        let got = e.read_f32(&td).unwrap();
        let mut want = Vec::new();
        for b in 0..batch {
            for i in 0..rows {
                let r = idx[b * rows + i] as usize;
                let start = b * src_batch + r * row_len;
                want.extend_from_slice(&src[start..start + row_len]);
            }
        }
        assert_close("gather", &got, &want, 0.0, 0.0);
    }
}

#[test]
fn readback_staging_buffers_are_reused() {
    // Its own engine: other tests share the process-wide one and its pool.
    let e = &dsup_wgpu::Engine::new(&dsup_wgpu::EngineOptions::default()).unwrap();
    let t = e.upload_f32("t", &[1.0, 2.0, 3.0], &[3]).unwrap();
    for _ in 0..5 {
        assert_eq!(e.read_f32(&t).unwrap(), [1.0, 2.0, 3.0]);
    }
    assert_eq!(e.pool().len(), 1, "one staging buffer, returned and reused");
}
