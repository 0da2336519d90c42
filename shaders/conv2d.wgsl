// Convolution as an implicit GEMM over channels-last (NHWC) tensors, both operands read through
// texture mirrors (vec4 i of a tensor is texel (i % MIRROR_WIDTH, i / MIRROR_WIDTH), see src/gpu/tensor.rs):
//
//   out[b, y, x, co] = bias[co] + sum_{ky, kx, ci} in[b, y*s - pad + ky, x*s - pad + kx, ci]
//                                                  * w[ky, kx, ci, co]
//                      (+ residual[b, y, x, co]) (ReLU)
//
// The weight is stored [kh * kw * in_c, out_c4 * 4] (out_c4 = ceil(out_c / 4), zero-padded) so
// one texel holds four output channels; in_c is a multiple of 4. BatchNorm is folded into w and bias at load time. Taps outside the
// image read as zero. Each invocation owns TM output pixels (along the flattened b*y*x axis) by
// TN4 vec4 of output channels, in separate variables (`// unroll` blocks, src/gpu/shader.rs).
// The uniform, the weight's binding and the epilogue are in conv2d_epilogue.wgsl.
//
// The lanes of a subgroup own different output channels of the same pixels, so they all need
// the same input texels. With SHARED (llvmpipe with subgroups, kernel `conv2d_sg`) lane l
// of a subgroup of SG owns the taps of pixels l, l + SG, ... of the invocation's TM, fetches
// them (zero outside the image) and subgroupBroadcast hands each to every lane: TMS = TM / SG
// fetches per group of 4 input channels instead of TM. All invocations of such a workgroup
// share its pixels (WG_Y = 1) and none leaves early, because a broadcast reads every lane.
// Without it (SG = 1, TMS = TM) each invocation fetches its pixels' taps itself.

const TM: u32 = 16u; // spec
const TN4: u32 = 2u; // spec
const WG_X: u32 = 8u; // spec
const WG_Y: u32 = 4u; // spec
const SG: u32 = 1u; // spec
const TMS: u32 = 16u; // spec
const SHARED: bool = false; // spec

// mirror 1 src texel_src

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(global_invocation_id) gid: vec3<u32>,
    // if SHARED
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    // if !SHARED
    let lane = 0u;
    // end if
    let plane = p.out_h * p.out_w;
    let npix = p.batch * plane;
    let out_c4 = (p.out_c + 3u) / 4u;
    let first_pix = gid.y * TM;
    let co40 = gid.x * TN4;
    // if !SHARED
    if ((first_pix >= npix) | (co40 >= out_c4)) {
        return;
    }
    // end if
    // unroll i < TMS
    let pix{i} = min(first_pix + {i}u * SG + lane, npix - 1u);
    let r{i} = pix{i} % plane;
    let iy0_{i} = i32((r{i} / p.out_w) * p.stride) - i32(p.pad);
    let ix0_{i} = i32((r{i} % p.out_w) * p.stride) - i32(p.pad);
    let img{i} = (pix{i} / plane) * p.in_h * p.in_w;
    // unroll l < SG
    // unroll j < TN4
    var acc{i}_{l}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // end unroll
    // unroll j < TN4
    let w_col{j} = min(co40 + {j}u, out_c4 - 1u);
    // end unroll
    for (var ky = 0u; ky < p.kh; ky++) {
        for (var kx = 0u; kx < p.kw; kx++) {
            // unroll i < TMS
            let iy{i} = iy0_{i} + i32(ky);
            let ix{i} = ix0_{i} + i32(kx);
            // `&`, not `&&`: a short-circuit becomes a branch per pixel, and SwiftShader (the
            // browsers' fallback adapter) took 74 s to compile TM=8 with them, 0.8 s without.
            let inside{i} = (iy{i} >= 0) & (iy{i} < i32(p.in_h)) & (ix{i} >= 0) & (ix{i} < i32(p.in_w));
            let base{i} = select(0u, (img{i} + u32(iy{i}) * p.in_w + u32(ix{i})) * p.in_c4, inside{i});
            // end unroll
            let tap_row = (ky * p.kw + kx) * p.in_c4 * 4u;
            for (var ci = 0u; ci < p.in_c4; ci++) {
                let w_row = (tap_row + ci * 4u) * out_c4;
                // unroll j < TN4
                let w0_{j} = texel_w(w_row + w_col{j});
                let w1_{j} = texel_w(w_row + out_c4 + w_col{j});
                let w2_{j} = texel_w(w_row + 2u * out_c4 + w_col{j});
                let w3_{j} = texel_w(w_row + 3u * out_c4 + w_col{j});
                // end unroll
                // unroll i < TMS
                let xs{i} = select(vec4<f32>(0.0), texel_src(base{i} + ci), inside{i});
                // unroll l < SG
                // if SHARED
                let x{i}_{l} = subgroupBroadcast(xs{i}, {l}u);
                // else
                let x{i}_{l} = xs{i};
                // end if
                // unroll j < TN4
                acc{i}_{l}_{j} += x{i}_{l}.x * w0_{j};
                acc{i}_{l}_{j} += x{i}_{l}.y * w1_{j};
                acc{i}_{l}_{j} += x{i}_{l}.z * w2_{j};
                acc{i}_{l}_{j} += x{i}_{l}.w * w3_{j};
                // end unroll
                // end unroll
                // end unroll
            }
        }
    }
    // unroll j < TN4
    let bias{j} = bias4(co40 + {j}u);
    // end unroll
    // unroll i < TMS
    // unroll l < SG
    // unroll j < TN4
    put4(acc{i}_{l}_{j}, bias{j}, first_pix + {i}u * SG + {l}u, npix, co40 + {j}u);
    // end unroll
    // end unroll
    // end unroll
}
