// Top-k of each batch row, descending, ties broken by the lower index, NaN after everything
// (even -inf). One workgroup per row, or per part of a row:
//   1. radix select: four 8-bit histogram passes find the exact key of the k-th element, T;
//   2. deterministic compaction: each invocation scans a contiguous chunk, and prefix sums give
//      every key > T and the lowest-indexed keys == T their slot among the k;
//   3. bitonic sort of the k (padded to a power of two) in workgroup memory.
// Keys are the f32 bit patterns mapped to an order-preserving u32; -0 equals +0 and NaN maps to 0.
//
// Split selection (a single frame would otherwise keep one workgroup busy): a first dispatch
// takes the top-k of each of `chunks` parts of a row (the last part takes the remainder); a
// second selects from those parts' winners, laid out part after part, and maps each winner's
// position back through `index_map` (the first dispatch's indices, local to their part) to its
// index in the row. Within a part the winners are in order and parts are in index order, so
// ties between equal keys still go to the lower row index.
//
// The radix digit search and the compaction's prefix sums are serial loops in one invocation
// (cheapest on a CPU, where a workgroup is one thread) or, with PARALLEL_SCAN (GPUs),
// log2(WG)-step prefix sums over all invocations: the same results.

struct Params {
    n: u32,
    k: u32,
    in_batch: u32,
    out_batch: u32,
    chunks: u32,        // parts per row (1: the whole row)
    chunk_len: u32,     // elements per part except the last
    map_k: u32,         // 0, or the first dispatch's k: positions are mapped through index_map
    map_chunk_len: u32, // the first dispatch's chunk_len
}

const WG: u32 = 256u;
const PARALLEL_SCAN: bool = false; // spec
const KMAX: u32 = host;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> values: array<f32>;
@group(0) @binding(2) var<storage, read_write> out_idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out_val: array<f32>;
@group(0) @binding(4) var<storage, read> index_map: array<u32>;

var<workgroup> hist: array<atomic<u32>, 256>;
var<workgroup> scan_gt: array<u32, WG>;
var<workgroup> scan_eq: array<u32, WG>;
var<workgroup> sel_key: array<u32, KMAX>;
var<workgroup> sel_idx: array<u32, KMAX>;
var<workgroup> sh_prefix: u32;
var<workgroup> sh_need: u32;

fn order_key(v: f32) -> u32 {
    let u = bitcast<u32>(v);
    let mag = u & 0x7fffffffu;
    if (mag > 0x7f800000u) {
        return 0u;
    }
    if (mag == 0u) {
        return 0x80000000u;
    }
    if ((u & 0x80000000u) != 0u) {
        return ~u;
    }
    return u | 0x80000000u;
}

// if PARALLEL_SCAN
// Inclusive prefix sums of scan_gt and scan_eq over the invocations, in place (Hillis-Steele),
// for every invocation to read when it returns. The values must be stored and behind a barrier.
fn inclusive_scan(lid: u32) {
    for (var offset = 1u; offset < WG; offset <<= 1u) {
        var g = scan_gt[lid];
        var e = scan_eq[lid];
        if (lid >= offset) {
            g += scan_gt[lid - offset];
            e += scan_eq[lid - offset];
        }
        workgroupBarrier();
        scan_gt[lid] = g;
        scan_eq[lid] = e;
        workgroupBarrier();
    }
}
// end if

fn comes_first(ka: u32, ia: u32, kb: u32, ib: u32) -> bool {
    return ka > kb || (ka == kb && ia < ib);
}

@compute @workgroup_size(WG, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let part = wid.x % p.chunks;
    let base = (wid.x / p.chunks) * p.in_batch + part * p.chunk_len;
    let n = select(p.chunk_len, p.n - part * p.chunk_len, part + 1u == p.chunks);
    let k = p.k;

    // 1. Radix select, most significant byte first.
    var prefix = 0u;
    var mask = 0u;
    var need = k;
    for (var round = 0u; round < 4u; round++) {
        let shift = 24u - round * 8u;
        atomicStore(&hist[lid], 0u);
        workgroupBarrier();
        for (var i = lid; i < n; i += WG) {
            let key = order_key(values[base + i]);
            if ((key & mask) == prefix) {
                atomicAdd(&hist[(key >> shift) & 255u], 1u);
            }
        }
        workgroupBarrier();
        // The highest digit whose count, with every higher digit's, reaches `need`.
        // if !PARALLEL_SCAN
        if (lid == 0u) {
            var above = 0u;
            var digit = 255u;
            loop {
                let c = atomicLoad(&hist[digit]);
                if ((above + c >= need) | (digit == 0u)) {
                    break;
                }
                above += c;
                digit -= 1u;
            }
            sh_prefix = prefix | (digit << shift);
            sh_need = need - above;
        }
        // else
        // Invocation i holds digit 255 - i: after the scan, scan_gt[i] counts the keys at or
        // above that digit and scan_gt[i - 1] those above it; one invocation sees the crossing.
        scan_gt[lid] = atomicLoad(&hist[255u - lid]);
        scan_eq[lid] = 0u;
        workgroupBarrier();
        inclusive_scan(lid);
        let digit = 255u - lid;
        let at_or_above = scan_gt[lid];
        let above = select(0u, scan_gt[max(lid, 1u) - 1u], lid > 0u);
        if (((at_or_above >= need) | (digit == 0u)) & (above < need)) {
            sh_prefix = prefix | (digit << shift);
            sh_need = need - above;
        }
        // end if
        workgroupBarrier();
        prefix = sh_prefix;
        need = sh_need;
        mask = mask | (255u << shift);
        workgroupBarrier();
    }
    let threshold = prefix;

    // 2. Compaction in index order.
    let chunk = (n + WG - 1u) / WG;
    let start = min(lid * chunk, n);
    let end = min(start + chunk, n);
    var gt = 0u;
    var eq = 0u;
    for (var i = start; i < end; i++) {
        let key = order_key(values[base + i]);
        gt += u32(key > threshold);
        eq += u32(key == threshold);
    }
    scan_gt[lid] = gt;
    scan_eq[lid] = eq;
    workgroupBarrier();
    // if !PARALLEL_SCAN
    if (lid == 0u) {
        var run_gt = 0u;
        var run_eq = 0u;
        for (var t = 0u; t < WG; t++) {
            let g = scan_gt[t];
            let e = scan_eq[t];
            scan_gt[t] = run_gt;
            scan_eq[t] = run_eq;
            run_gt += g;
            run_eq += e;
        }
        sh_prefix = run_gt;
    }
    workgroupBarrier();
    let total_gt = sh_prefix;
    var slot_gt = scan_gt[lid];
    var slot_eq = scan_eq[lid];
    // else
    inclusive_scan(lid);
    let total_gt = scan_gt[WG - 1u];
    var slot_gt = scan_gt[lid] - gt;
    var slot_eq = scan_eq[lid] - eq;
    // end if
    for (var i = start; i < end; i++) {
        let key = order_key(values[base + i]);
        if (key > threshold) {
            sel_key[slot_gt] = key;
            sel_idx[slot_gt] = i;
            slot_gt += 1u;
        } else if (key == threshold && slot_eq < need) {
            sel_key[total_gt + slot_eq] = key;
            sel_idx[total_gt + slot_eq] = i;
            slot_eq += 1u;
        }
    }
    var width = 1u;
    while (width < k) {
        width <<= 1u;
    }
    for (var i = k + lid; i < width; i += WG) {
        sel_key[i] = 0u;
        sel_idx[i] = 0xffffffffu;
    }
    workgroupBarrier();

    // 3. Bitonic sort into "comes first" order.
    for (var size = 2u; size <= width; size <<= 1u) {
        for (var stride = size >> 1u; stride > 0u; stride >>= 1u) {
            for (var t = lid; t < width / 2u; t += WG) {
                let i = 2u * stride * (t / stride) + (t % stride);
                let j = i + stride;
                let first_block = (i & size) == 0u;
                let ki = sel_key[i];
                let kj = sel_key[j];
                let ii = sel_idx[i];
                let ij = sel_idx[j];
                if (comes_first(ki, ii, kj, ij) != first_block) {
                    sel_key[i] = kj;
                    sel_key[j] = ki;
                    sel_idx[i] = ij;
                    sel_idx[j] = ii;
                }
            }
            workgroupBarrier();
        }
    }

    let out = wid.x * p.out_batch;
    for (var t = lid; t < k; t += WG) {
        let i = sel_idx[t];
        var index = i;
        if (p.map_k != 0u) {
            index = index_map[base + i] + (i / p.map_k) * p.map_chunk_len;
        }
        out_idx[out + t] = index;
        out_val[out + t] = values[base + i];
    }
}
