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
    let j0 = (wid.x * WG + lid) * RB;
    let h = wid.y;
    let b = wid.z;
    // unroll r < RB
    let key{r} = min(j0 + {r}u, p.nk - 1u);
    let ka{r} = at(p.k, b, key{r}, h);
    let va{r} = at(p.v, b, key{r}, h);
    // unroll c < HD4
    let k{r}_{c} = k[ka{r} + {c}u];
    let v{r}_{c} = v[va{r} + {c}u];
    var dk{r}_{c} = vec4<f32>(0.0);
    var dv{r}_{c} = vec4<f32>(0.0);
    // end unroll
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
        // unroll ii < TK
        let ok{ii} = WHOLE | (i0 + {ii}u < p.nq);
        let st{ii} = subgroupBroadcast(sts, {ii}u);
        // end unroll
        // unroll r < RB
        // Score-major: each of the key's channel groups is read once for the step's TK queries.
        // unroll ii < TK
        var s{r}_{ii} = 0.0;
        var dp{r}_{ii} = 0.0;
        // end unroll
        // unroll c < HD4
        // unroll ii < TK
        s{r}_{ii} = s{r}_{ii} + dot(subgroupBroadcast(qs{c}, {ii}u), k{r}_{c});
        dp{r}_{ii} = dp{r}_{ii} + dot(subgroupBroadcast(gs{c}, {ii}u), v{r}_{c});
        // end unroll
        // end unroll
        // unroll ii < TK
        let prob{r}_{ii} = select(0.0, exp(s{r}_{ii} * p.scale - st{ii}.x), ok{ii});
        let ds{r}_{ii} = prob{r}_{ii} * (dp{r}_{ii} - st{ii}.y);
        // end unroll
        // Accumulator-major: each accumulator takes the step's TK queries while it sits in a
        // register, instead of a spill round trip per query.
        // unroll c < HD4
        var dva{r}_{c} = dv{r}_{c};
        var dka{r}_{c} = dk{r}_{c};
        // unroll ii < TK
        dva{r}_{c} = dva{r}_{c} + prob{r}_{ii} * subgroupBroadcast(gs{c}, {ii}u);
        dka{r}_{c} = dka{r}_{c} + ds{r}_{ii} * subgroupBroadcast(qs{c}, {ii}u);
        // end unroll
        dv{r}_{c} = dva{r}_{c};
        dk{r}_{c} = dka{r}_{c};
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
            // unroll ii < TK
            let ok{ii} = t + {ii}u < n;
            let st{ii} = tile_stats[t + {ii}u];
            // unroll c < HD4
            let q{ii}_{c} = tile_q[(t + {ii}u) * HD4 + {c}u];
            let g{ii}_{c} = tile_g[(t + {ii}u) * HD4 + {c}u];
            // end unroll
            // unroll r < RB
            var s{r}_{ii} = 0.0;
            var dp{r}_{ii} = 0.0;
            // unroll c < HD4
            s{r}_{ii} = s{r}_{ii} + dot(q{ii}_{c}, k{r}_{c});
            dp{r}_{ii} = dp{r}_{ii} + dot(g{ii}_{c}, v{r}_{c});
            // end unroll
            let prob{r}_{ii} = select(0.0, exp(s{r}_{ii} * p.scale - st{ii}.x), ok{ii});
            let ds{r}_{ii} = prob{r}_{ii} * (dp{r}_{ii} - st{ii}.y);
            // unroll c < HD4
            dv{r}_{c} = dv{r}_{c} + prob{r}_{ii} * g{ii}_{c};
            dk{r}_{c} = dk{r}_{c} + ds{r}_{ii} * q{ii}_{c};
            // end unroll
            // end unroll
            // end unroll
        }
        workgroupBarrier();
    }
    // end if
    // unroll r < RB
    if (j0 + {r}u < p.nk) {
        let dka{r} = at(p.d_k, b, j0 + {r}u, h);
        let dva{r} = at(p.d_v, b, j0 + {r}u, h);
        // unroll c < HD4
        d_k[dka{r} + {c}u] = dk{r}_{c} * p.scale;
        d_v[dva{r} + {c}u] = dv{r}_{c};
        // end unroll
    }
    // end unroll
}
