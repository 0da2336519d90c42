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
    let i = wid.x * WG + lid;
    let h = wid.y;
    let b = wid.z;
    // Invocations past the last query load tiles with the others and write nothing.
    let qa = at(p.q, b, min(i, p.nq - 1u), h);
    // unroll c < HD4
    let q{c} = q[qa + {c}u];
    // end unroll
    var m = NEG_BIG;
    var l = 0.0;
    // if SHARED
    for (var j0 = 0u; j0 < p.nk; j0 = j0 + TK) {
        let ka = at(p.k, b, min(j0 + lane, p.nk - 1u), h);
        // unroll c < HD4
        let ks{c} = k[ka + {c}u];
        // end unroll
        var mx = m;
        // unroll jj < TK
        var s{jj} = 0.0;
        // unroll c < HD4
        s{jj} = s{jj} + dot(q{c}, subgroupBroadcast(ks{c}, {jj}u));
        // end unroll
        s{jj} = select(NEG_BIG, s{jj} * p.scale, j0 + {jj}u < p.nk);
        mx = max(mx, s{jj});
        // end unroll
        l = l * exp(m - mx);
        // unroll jj < TK
        l = l + exp(s{jj} - mx);
        // end unroll
        m = mx;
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
            var mx = m;
            // unroll jj < TK
            var s{jj} = 0.0;
            // unroll c < HD4
            s{jj} = s{jj} + dot(q{c}, tile_k[(t + {jj}u) * HD4 + {c}u]);
            // end unroll
            s{jj} = select(NEG_BIG, s{jj} * p.scale, t + {jj}u < n);
            mx = max(mx, s{jj});
            // end unroll
            l = l * exp(m - mx);
            // unroll jj < TK
            l = l + exp(s{jj} - mx);
            // end unroll
            m = mx;
        }
        workgroupBarrier();
    }
    // end if
    if (i >= p.nq) {
        return;
    }
    let oa = at(p.o, b, i, h);
    let da = at(p.d_o, b, i, h);
    var d = 0.0;
    // unroll c < HD4
    d = d + dot(d_o[da + {c}u], o[oa + {c}u]);
    // end unroll
    stats[stat_index(b, h, i)] = vec2<f32>(m + log(l), d);
}
