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
    let i0 = (wid.x * WG + lid) * RB;
    let h = wid.y;
    let b = wid.z;
    // unroll r < RB
    let row{r} = min(i0 + {r}u, p.nq - 1u);
    let qa{r} = at(p.q, b, row{r}, h);
    let da{r} = at(p.d_o, b, row{r}, h);
    // unroll c < HD4
    let q{r}_{c} = q[qa{r} + {c}u];
    let g{r}_{c} = d_o[da{r} + {c}u];
    var acc{r}_{c} = vec4<f32>(0.0);
    // end unroll
    let st{r} = stats[stat_index(b, h, row{r})];
    // end unroll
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
        let ok{jj} = WHOLE | (j0 + {jj}u < p.nk);
        // end unroll
        // unroll r < RB
        // Score-major: each of the query's channel groups is read once for the step's TK keys.
        // unroll jj < TK
        var s{r}_{jj} = 0.0;
        var dp{r}_{jj} = 0.0;
        // end unroll
        // unroll c < HD4
        // unroll jj < TK
        s{r}_{jj} = s{r}_{jj} + dot(q{r}_{c}, subgroupBroadcast(ks{c}, {jj}u));
        dp{r}_{jj} = dp{r}_{jj} + dot(g{r}_{c}, subgroupBroadcast(vs{c}, {jj}u));
        // end unroll
        // end unroll
        // unroll jj < TK
        let ds{r}_{jj} = select(0.0, exp(s{r}_{jj} * p.scale - st{r}.x) * (dp{r}_{jj} - st{r}.y), ok{jj});
        // end unroll
        // Accumulator-major: each accumulator takes the step's TK keys while it sits in a
        // register, instead of a spill round trip per key.
        // unroll c < HD4
        var sum{r}_{c} = acc{r}_{c};
        // unroll jj < TK
        sum{r}_{c} = sum{r}_{c} + ds{r}_{jj} * subgroupBroadcast(ks{c}, {jj}u);
        // end unroll
        acc{r}_{c} = sum{r}_{c};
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
            let ok{jj} = t + {jj}u < n;
            // unroll c < HD4
            let k{jj}_{c} = tile_k[(t + {jj}u) * HD4 + {c}u];
            let v{jj}_{c} = tile_v[(t + {jj}u) * HD4 + {c}u];
            // end unroll
            // unroll r < RB
            var s{r}_{jj} = 0.0;
            var dp{r}_{jj} = 0.0;
            // unroll c < HD4
            s{r}_{jj} = s{r}_{jj} + dot(q{r}_{c}, k{jj}_{c});
            dp{r}_{jj} = dp{r}_{jj} + dot(g{r}_{c}, v{jj}_{c});
            // end unroll
            let ds{r}_{jj} = select(0.0, exp(s{r}_{jj} * p.scale - st{r}.x) * (dp{r}_{jj} - st{r}.y), ok{jj});
            // unroll c < HD4
            acc{r}_{c} = acc{r}_{c} + ds{r}_{jj} * k{jj}_{c};
            // end unroll
            // end unroll
            // end unroll
        }
        workgroupBarrier();
    }
    // end if
    // unroll r < RB
    if (i0 + {r}u < p.nq) {
        let oa{r} = at(p.d_q, b, i0 + {r}u, h);
        // unroll c < HD4
        d_q[oa{r} + {c}u] = acc{r}_{c} * p.scale;
        // end unroll
    }
    // end unroll
}
