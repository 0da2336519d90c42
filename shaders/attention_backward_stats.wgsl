// Attention backward, pass 1: each query's log-sum-exp of its scaled scores and D = dO . O.
// The keys stream through workgroup memory a tile at a time, every invocation of the
// workgroup reading each key once from there; with SHARED, through the subgroup's lanes.

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> o: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> d_o: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> stats: array<vec2<f32>>;

var<workgroup> tile_k: array<vec4<f32>, WG * HD4>;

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
    // Invocations past the last query load tiles with the others and write nothing.
    // unroll r < RB
    let qa{r} = at(p.q, b, min(i0 + {r}u, p.nq - 1u), h);
    // unroll c < HD4
    let q{r}_{c} = q[qa{r} + {c}u];
    // end unroll
    var m{r} = NEG_BIG;
    var l{r} = 0.0;
    // end unroll
    // if SHARED
    for (var j0 = 0u; j0 < p.nk; j0 = j0 + TK) {
        let ka = at(p.k, b, min(j0 + lane, p.nk - 1u), h);
        // unroll c < HD4
        let ks{c} = k[ka + {c}u];
        // end unroll
        // unroll jj < TK
        let ok{jj} = WHOLE | (j0 + {jj}u < p.nk);
        // unroll c < HD4
        let k{jj}_{c} = subgroupBroadcast(ks{c}, {jj}u);
        // end unroll
        // unroll r < RB
        var s{r}_{jj} = 0.0;
        // unroll c < HD4
        s{r}_{jj} = s{r}_{jj} + dot(q{r}_{c}, k{jj}_{c});
        // end unroll
        s{r}_{jj} = select(NEG_BIG, s{r}_{jj} * p.scale, ok{jj});
        // end unroll
        // end unroll
        // unroll r < RB
        var mx{r} = m{r};
        // unroll jj < TK
        mx{r} = max(mx{r}, s{r}_{jj});
        // end unroll
        l{r} = l{r} * exp(m{r} - mx{r});
        // unroll jj < TK
        l{r} = l{r} + exp(s{r}_{jj} - mx{r});
        // end unroll
        m{r} = mx{r};
        // end unroll
    }
    // else
    for (var j0 = 0u; j0 < p.nk; j0 = j0 + WG) {
        let n = min(WG, p.nk - j0);
        let ka = at(p.k, b, min(j0 + lid, p.nk - 1u), h);
        // unroll c < HD4
        tile_k[lid * HD4 + {c}u] = k[ka + {c}u];
        // end unroll
        workgroupBarrier();
        // TK keys a step, their maximum first: one rescale of the running sum per step.
        for (var t = 0u; t < n; t = t + TK) {
            // unroll jj < TK
            let ok{jj} = t + {jj}u < n;
            // unroll r < RB
            var s{r}_{jj} = 0.0;
            // unroll c < HD4
            s{r}_{jj} = s{r}_{jj} + dot(q{r}_{c}, tile_k[(t + {jj}u) * HD4 + {c}u]);
            // end unroll
            s{r}_{jj} = select(NEG_BIG, s{r}_{jj} * p.scale, ok{jj});
            // end unroll
            // end unroll
            // unroll r < RB
            var mx{r} = m{r};
            // unroll jj < TK
            mx{r} = max(mx{r}, s{r}_{jj});
            // end unroll
            l{r} = l{r} * exp(m{r} - mx{r});
            // unroll jj < TK
            l{r} = l{r} + exp(s{r}_{jj} - mx{r});
            // end unroll
            m{r} = mx{r};
            // end unroll
        }
        workgroupBarrier();
    }
    // end if
    // unroll r < RB
    if (i0 + {r}u < p.nq) {
        let oa{r} = at(p.o, b, i0 + {r}u, h);
        let da{r} = at(p.d_o, b, i0 + {r}u, h);
        var d{r} = 0.0;
        // unroll c < HD4
        d{r} = d{r} + dot(d_o[da{r} + {c}u], o[oa{r} + {c}u]);
        // end unroll
        stats[stat_index(b, h, i0 + {r}u)] = vec2<f32>(m{r} + log(l{r}), d{r});
    }
    // end unroll
}
