// Convolution for GPUs: the implicit GEMM of conv2d.wgsl (same geometry, weight layout and
// epilogue; conv2d_epilogue.wgsl follows this file in the kernel's source) with its operand
// tiles staged through workgroup memory. The input is read from its storage buffer, not a
// texture mirror, so the activation needs no buffer-to-texture copy; the weight (a frozen
// mirror) is read through its texture.
//
// Invocation (x, y) of a workgroup owns TM output pixels by TN4 vec4 of output channels, as in
// the register kernel. Per kernel tap and per BK4 vec4s of input channels, the workgroup gathers
// the WG_Y * TM pixels' input vec4s (zero outside the image) and the 4 * BK4 weight rows of its
// WG_X * TN4 output vec4s into workgroup memory, each element by one invocation, and every
// invocation multiplies from there.

const TM: u32 = 4u; // spec
const TN4: u32 = 1u; // spec
const WG_X: u32 = 16u; // spec
const WG_Y: u32 = 16u; // spec
const BK4: u32 = 4u; // spec

const THREADS: u32 = WG_X * WG_Y;
const TILE_PIX: u32 = WG_Y * TM;
const TILE_N4: u32 = WG_X * TN4;
const A_TILE: u32 = TILE_PIX * BK4;
const B_TILE: u32 = 4u * BK4 * TILE_N4;

@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;

var<workgroup> a_tile: array<vec4<f32>, A_TILE>;
var<workgroup> b_tile: array<vec4<f32>, B_TILE>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let plane = p.out_h * p.out_w;
    let npix = p.batch * plane;
    let out_c4 = (p.out_c + 3u) / 4u;
    let in_c = p.in_c4 * 4u;
    let tile_pix0 = wid.y * TILE_PIX;
    let tile_co40 = wid.x * TILE_N4;
    let my_pix = lid.y * TM;
    let my_co4 = lid.x * TN4;
    // unroll i < TM
    // unroll j < TN4
    var acc{i}_{j} = vec4<f32>(0.0);
    // end unroll
    // end unroll
    // Every invocation runs every step (the bounds are uniform), so all reach the barriers.
    for (var ky = 0u; ky < p.kh; ky++) {
        for (var kx = 0u; kx < p.kw; kx++) {
            let tap_row = (ky * p.kw + kx) * in_c;
            for (var ci0 = 0u; ci0 < p.in_c4; ci0 += BK4) {
                for (var t = li; t < A_TILE; t += THREADS) {
                    let pix = min(tile_pix0 + t / BK4, npix - 1u);
                    let cq = ci0 + t % BK4;
                    let r = pix % plane;
                    let iy = i32((r / p.out_w) * p.stride + ky) - i32(p.pad);
                    let ix = i32((r % p.out_w) * p.stride + kx) - i32(p.pad);
                    let inside = (iy >= 0) & (iy < i32(p.in_h)) & (ix >= 0) & (ix < i32(p.in_w)) & (cq < p.in_c4);
                    let img = (pix / plane) * p.in_h * p.in_w;
                    let at = select(0u, (img + u32(iy) * p.in_w + u32(ix)) * p.in_c4 + cq, inside);
                    a_tile[t] = select(vec4<f32>(0.0), src[at], inside);
                }
                for (var t = li; t < B_TILE; t += THREADS) {
                    let kk = ci0 * 4u + t / TILE_N4;
                    let col4 = min(tile_co40 + t % TILE_N4, out_c4 - 1u);
                    let v = texel_w((tap_row + min(kk, in_c - 1u)) * out_c4 + col4);
                    b_tile[t] = select(vec4<f32>(0.0), v, kk < in_c);
                }
                workgroupBarrier();
                for (var q = 0u; q < BK4; q++) {
                    let b_row = q * 4u * TILE_N4 + my_co4;
                    // unroll j < TN4
                    let w0_{j} = b_tile[b_row + {j}u];
                    let w1_{j} = b_tile[b_row + TILE_N4 + {j}u];
                    let w2_{j} = b_tile[b_row + 2u * TILE_N4 + {j}u];
                    let w3_{j} = b_tile[b_row + 3u * TILE_N4 + {j}u];
                    // end unroll
                    // unroll i < TM
                    let x{i} = a_tile[(my_pix + {i}u) * BK4 + q];
                    // unroll j < TN4
                    acc{i}_{j} += x{i}.x * w0_{j};
                    acc{i}_{j} += x{i}.y * w1_{j};
                    acc{i}_{j} += x{i}.z * w2_{j};
                    acc{i}_{j} += x{i}.w * w3_{j};
                    // end unroll
                    // end unroll
                }
                workgroupBarrier();
            }
        }
    }
    let first_pix = tile_pix0 + my_pix;
    let co40 = tile_co40 + my_co4;
    // unroll j < TN4
    let bias{j} = bias4(co40 + {j}u);
    // end unroll
    // unroll i < TM
    // unroll j < TN4
    put4(acc{i}_{j}, bias{j}, first_pix + {i}u, npix, co40 + {j}u);
    // end unroll
    // end unroll
}
