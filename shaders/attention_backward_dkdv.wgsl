// Attention backward, pass 3: each key's and value's gradient, the queries, their output
// gradients and statistics streaming through workgroup memory a tile at a time (with SHARED,
// through the subgroup's lanes).

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> d_o: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> stats: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> d_k: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> d_v: array<vec4<f32>>;

var<workgroup> tile_q: array<vec4<f32>, WG * HD4>;
var<workgroup> tile_g: array<vec4<f32>, WG * HD4>;
var<workgroup> tile_stats: array<vec2<f32>, WG>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    // if SHARED
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    let j = wid.x * WG + lid;
    let h = wid.y;
    let b = wid.z;
    let key = min(j, p.nk - 1u);
    let ka = at(p.k, b, key, h);
    let va = at(p.v, b, key, h);
    // unroll c < HD4
    let k{c} = k[ka + {c}u];
    let v{c} = v[va + {c}u];
    var dk{c} = vec4<f32>(0.0);
    var dv{c} = vec4<f32>(0.0);
    // end unroll
    // if SHARED
    for (var i0 = 0u; i0 < p.nq; i0 = i0 + TK) {
        let row = min(i0 + lane, p.nq - 1u);
        let qa = at(p.q, b, row, h);
        let da = at(p.d_o, b, row, h);
        // unroll c < HD4
        let qs{c} = q[qa + {c}u];
        let gs{c} = d_o[da + {c}u];
        // end unroll
        let sts = stats[stat_index(b, h, row)];
        // unroll jj < TK
        let st{jj} = subgroupBroadcast(sts, {jj}u);
        var s{jj} = 0.0;
        var dp{jj} = 0.0;
        // unroll c < HD4
        let q{jj}_{c} = subgroupBroadcast(qs{c}, {jj}u);
        let g{jj}_{c} = subgroupBroadcast(gs{c}, {jj}u);
        s{jj} = s{jj} + dot(q{jj}_{c}, k{c});
        dp{jj} = dp{jj} + dot(g{jj}_{c}, v{c});
        // end unroll
        let prob{jj} = select(0.0, exp(s{jj} * p.scale - st{jj}.x), i0 + {jj}u < p.nq);
        let ds{jj} = prob{jj} * (dp{jj} - st{jj}.y);
        // unroll c < HD4
        dv{c} = dv{c} + prob{jj} * g{jj}_{c};
        dk{c} = dk{c} + ds{jj} * q{jj}_{c};
        // end unroll
        // end unroll
    }
    // else
    for (var i0 = 0u; i0 < p.nq; i0 = i0 + WG) {
        let n = min(WG, p.nq - i0);
        let row = min(i0 + lid, p.nq - 1u);
        let qa = at(p.q, b, row, h);
        let da = at(p.d_o, b, row, h);
        // unroll c < HD4
        tile_q[lid * HD4 + {c}u] = q[qa + {c}u];
        tile_g[lid * HD4 + {c}u] = d_o[da + {c}u];
        // end unroll
        tile_stats[lid] = stats[stat_index(b, h, row)];
        workgroupBarrier();
        for (var t = 0u; t < n; t = t + TK) {
            // unroll jj < TK
            let st{jj} = tile_stats[t + {jj}u];
            var s{jj} = 0.0;
            var dp{jj} = 0.0;
            // unroll c < HD4
            s{jj} = s{jj} + dot(tile_q[(t + {jj}u) * HD4 + {c}u], k{c});
            dp{jj} = dp{jj} + dot(tile_g[(t + {jj}u) * HD4 + {c}u], v{c});
            // end unroll
            let ok{jj} = t + {jj}u < n;
            let prob{jj} = select(0.0, exp(s{jj} * p.scale - st{jj}.x), ok{jj});
            let ds{jj} = prob{jj} * (dp{jj} - st{jj}.y);
            // unroll c < HD4
            dv{c} = dv{c} + prob{jj} * tile_g[(t + {jj}u) * HD4 + {c}u];
            dk{c} = dk{c} + ds{jj} * tile_q[(t + {jj}u) * HD4 + {c}u];
            // end unroll
            // end unroll
        }
        workgroupBarrier();
    }
    // end if
    if (j >= p.nk) {
        return;
    }
    let dka = at(p.d_k, b, j, h);
    let dva = at(p.d_v, b, j, h);
    // unroll c < HD4
    d_k[dka + {c}u] = dk{c} * p.scale;
    d_v[dva + {c}u] = dv{c};
    // end unroll
}
