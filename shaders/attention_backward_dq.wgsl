// Attention backward, pass 2: each query's gradient, the keys and values streaming through
// workgroup memory a tile at a time (with SHARED, through the subgroup's lanes).

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> d_o: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> stats: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> d_q: array<vec4<f32>>;

var<workgroup> tile_k: array<vec4<f32>, WG * HD4>;
var<workgroup> tile_v: array<vec4<f32>, WG * HD4>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    // if SHARED
    @builtin(subgroup_invocation_id) lane: u32,
    // end if
) {
    let i = wid.x * WG + lid;
    let h = wid.y;
    let b = wid.z;
    let row = min(i, p.nq - 1u);
    let qa = at(p.q, b, row, h);
    let da = at(p.d_o, b, row, h);
    // unroll c < HD4
    let q{c} = q[qa + {c}u];
    let g{c} = d_o[da + {c}u];
    var acc{c} = vec4<f32>(0.0);
    // end unroll
    let st = stats[stat_index(b, h, row)];
    // if SHARED
    for (var j0 = 0u; j0 < p.nk; j0 = j0 + TK) {
        let key = min(j0 + lane, p.nk - 1u);
        let ka = at(p.k, b, key, h);
        let va = at(p.v, b, key, h);
        // unroll c < HD4
        let ks{c} = k[ka + {c}u];
        let vs{c} = v[va + {c}u];
        // end unroll
        // unroll jj < TK
        var s{jj} = 0.0;
        var dp{jj} = 0.0;
        // unroll c < HD4
        let k{jj}_{c} = subgroupBroadcast(ks{c}, {jj}u);
        s{jj} = s{jj} + dot(q{c}, k{jj}_{c});
        dp{jj} = dp{jj} + dot(g{c}, subgroupBroadcast(vs{c}, {jj}u));
        // end unroll
        let ds{jj} = select(0.0, exp(s{jj} * p.scale - st.x) * (dp{jj} - st.y), j0 + {jj}u < p.nk);
        // unroll c < HD4
        acc{c} = acc{c} + ds{jj} * k{jj}_{c};
        // end unroll
        // end unroll
    }
    // else
    for (var j0 = 0u; j0 < p.nk; j0 = j0 + WG) {
        let n = min(WG, p.nk - j0);
        let key = min(j0 + lid, p.nk - 1u);
        let ka = at(p.k, b, key, h);
        let va = at(p.v, b, key, h);
        // unroll c < HD4
        tile_k[lid * HD4 + {c}u] = k[ka + {c}u];
        tile_v[lid * HD4 + {c}u] = v[va + {c}u];
        // end unroll
        workgroupBarrier();
        for (var t = 0u; t < n; t = t + TK) {
            // unroll jj < TK
            var s{jj} = 0.0;
            var dp{jj} = 0.0;
            // unroll c < HD4
            s{jj} = s{jj} + dot(q{c}, tile_k[(t + {jj}u) * HD4 + {c}u]);
            dp{jj} = dp{jj} + dot(g{c}, tile_v[(t + {jj}u) * HD4 + {c}u]);
            // end unroll
            let ds{jj} = select(0.0, exp(s{jj} * p.scale - st.x) * (dp{jj} - st.y), t + {jj}u < n);
            // unroll c < HD4
            acc{c} = acc{c} + ds{jj} * tile_k[(t + {jj}u) * HD4 + {c}u];
            // end unroll
            // end unroll
        }
        workgroupBarrier();
    }
    // end if
    if (i >= p.nq) {
        return;
    }
    let oa = at(p.d_q, b, i, h);
    // unroll c < HD4
    d_q[oa + {c}u] = acc{c} * p.scale;
    // end unroll
}
