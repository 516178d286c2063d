// Adaptive density control, the original 3DGS's densify_and_prune, on the
// device (host: src/kernels/splat_densify.rs, which documents the rules and
// the output order). Six entry points, run in this order by the host:
//
//   classify     per Gaussian: three 0/1 flags (original kept, clone kept,
//                split children kept), scanned by prefix_sum afterwards
//   count_outputs one invocation: kept, clones, split parents, new length
//   route        per Gaussian: for every output slot it fills, the source
//                Gaussian and the kind (0 kept, 1 clone, 2 + k child k)
//   gather       per output float of one parameter or moment group
//   split_means  per output Gaussian: the means, children sampled
//   reset_opacity per Gaussian: logit = min(logit, reset), its moments zeroed
//
// Every threshold arrives in the uniform already in the stored parameter's
// space (log scales, opacity logits), computed by the host in f64, so the
// decisions here are comparisons only and agree bit for bit with the CPU
// reference. The gradient test is `accum >= threshold * count` (products
// are correctly rounded in WGSL, quotients are not).

const WG: u32 = 256u;
// Output kinds in `route`.
const KIND_KEPT: u32 = 0u;
const KIND_CLONE: u32 = 1u;
// Gather modes.
const MODE_COPY: u32 = 0u;    // every output copies its source
const MODE_MOMENT: u32 = 1u;  // kept copy, new Gaussians start at zero
const MODE_SCALES: u32 = 2u;  // children's log scales shrink by split_log_shrink

struct Params {
    // Gaussians (classify, route, reset_opacity, split_means: after) or
    // floats after (gather).
    n: u32,
    // Floats per Gaussian of the gathered group.
    floats: u32,
    mode: u32,
    // Children per split Gaussian.
    split_n: u32,
    grad_threshold: f32,
    // ln(percent_dense * extent): larger Gaussians split, others clone.
    clone_max_log_scale: f32,
    // logit(min_opacity): below it a Gaussian is pruned.
    prune_logit: f32,
    // ln(0.1 * extent), or +inf when the size prunes are off.
    world_max_log_scale: f32,
    // Largest screen radius kept (px), or +inf.
    screen_max: f32,
    // ln(0.8 N): a child's log scale is its parent's minus this.
    split_log_shrink: f32,
    seed: u32,
    // logit(reset opacity).
    reset_logit: f32,
}

@group(0) @binding(0) var<uniform> params: Params;

// classify
@group(0) @binding(1) var<storage, read> c_log_scales: array<f32>;
@group(0) @binding(2) var<storage, read> c_opacity: array<f32>;
@group(0) @binding(3) var<storage, read> c_stats: array<f32>;
@group(0) @binding(4) var<storage, read_write> keep_flags: array<u32>;
@group(0) @binding(5) var<storage, read_write> clone_flags: array<u32>;
@group(0) @binding(6) var<storage, read_write> split_flags: array<u32>;

// count: each total is one word from its scan.
@group(0) @binding(7) var<storage, read> keep_total: array<u32>;
@group(0) @binding(8) var<storage, read> clone_total: array<u32>;
@group(0) @binding(9) var<storage, read> split_total: array<u32>;
@group(0) @binding(10) var<storage, read_write> counts: array<u32>;

// route
@group(0) @binding(11) var<storage, read> r_keep: array<u32>;
@group(0) @binding(12) var<storage, read> r_clone: array<u32>;
@group(0) @binding(13) var<storage, read> r_split: array<u32>;
@group(0) @binding(14) var<storage, read> keep_offsets: array<u32>;
@group(0) @binding(15) var<storage, read> clone_offsets: array<u32>;
@group(0) @binding(16) var<storage, read> split_offsets: array<u32>;
@group(0) @binding(17) var<storage, read> r_counts: array<u32>;
@group(0) @binding(18) var<storage, read_write> route_out: array<u32>;

// gather
@group(0) @binding(19) var<storage, read> g_route: array<u32>;
@group(0) @binding(20) var<storage, read> g_src: array<f32>;
@group(0) @binding(21) var<storage, read_write> g_dst: array<f32>;

// split_means
@group(0) @binding(22) var<storage, read> m_route: array<u32>;
@group(0) @binding(23) var<storage, read> m_means: array<f32>;
@group(0) @binding(24) var<storage, read> m_log_scales: array<f32>;
@group(0) @binding(25) var<storage, read> m_quats: array<f32>;
@group(0) @binding(26) var<storage, read_write> m_dst: array<f32>;

// reset_opacity
@group(0) @binding(27) var<storage, read_write> o_logits: array<f32>;
@group(0) @binding(28) var<storage, read_write> o_m: array<f32>;
@group(0) @binding(29) var<storage, read_write> o_v: array<f32>;

fn pruned(logit: f32, max_log_scale: f32, radius: f32) -> bool {
    return logit < params.prune_logit
        || max_log_scale > params.world_max_log_scale
        || radius > params.screen_max;
}

@compute @workgroup_size(256)
fn classify(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let accum = c_stats[3u * i];
    let count = c_stats[3u * i + 1u];
    let radius = c_stats[3u * i + 2u];
    let s = max(max(c_log_scales[3u * i], c_log_scales[3u * i + 1u]), c_log_scales[3u * i + 2u]);
    let o = c_opacity[i];
    let dense = count > 0.0 && accum >= params.grad_threshold * count;
    let big = s > params.clone_max_log_scale;
    let split = dense && big;
    let clone = dense && !big;
    // New Gaussians start with a zero max radius (densification_postfix).
    keep_flags[i] = u32(!split && !pruned(o, s, radius));
    clone_flags[i] = u32(clone && !pruned(o, s, 0.0));
    split_flags[i] = u32(split && !pruned(o, s - params.split_log_shrink, 0.0));
}

// One invocation's work; 256 wide like the others so the contract's
// workgroup-size checks see a single size.
@compute @workgroup_size(256)
fn count_outputs(@builtin(local_invocation_index) lid: u32) {
    if lid != 0u {
        return;
    }
    let kept = keep_total[0];
    let clones = clone_total[0];
    let parents = split_total[0];
    counts[0] = kept;
    counts[1] = clones;
    counts[2] = parents;
    counts[3] = kept + clones + params.split_n * parents;
}

@compute @workgroup_size(256)
fn route(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let kept = r_counts[0];
    let clones = r_counts[1];
    let parents = r_counts[2];
    if r_keep[i] != 0u {
        let d = keep_offsets[i];
        route_out[2u * d] = i;
        route_out[2u * d + 1u] = KIND_KEPT;
    }
    if r_clone[i] != 0u {
        let d = kept + clone_offsets[i];
        route_out[2u * d] = i;
        route_out[2u * d + 1u] = KIND_CLONE;
    }
    if r_split[i] != 0u {
        for (var k = 0u; k < params.split_n; k = k + 1u) {
            let d = kept + clones + k * parents + split_offsets[i];
            route_out[2u * d] = i;
            route_out[2u * d + 1u] = 2u + k;
        }
    }
}

@compute @workgroup_size(256)
fn gather(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let t = invocation_from_folded(lid, wid, nwg, WG);
    if t >= params.n {
        return;
    }
    let d = t / params.floats;
    let f = t - d * params.floats;
    let src = g_route[2u * d];
    let kind = g_route[2u * d + 1u];
    var x = g_src[src * params.floats + f];
    if params.mode == MODE_MOMENT && kind != KIND_KEPT {
        x = 0.0;
    }
    if params.mode == MODE_SCALES && kind >= 2u {
        x = x - params.split_log_shrink;
    }
    g_dst[t] = x;
}

// 32-bit PCG hash (Jarzynski and Olano, "Hash Functions for GPU Rendering").
fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Uniform draw `j` of axis `axis` of child `k` of Gaussian `i`.
fn draw(i: u32, k: u32, axis: u32, j: u32) -> u32 {
    return pcg(params.seed ^ pcg(i ^ pcg(k * 8u + axis * 2u + j)));
}

// One standard normal (Box-Muller, cosine branch) for (i, k, axis).
fn normal(i: u32, k: u32, axis: u32) -> f32 {
    let u1 = f32((draw(i, k, axis, 0u) >> 8u) + 1u) * (1.0 / 16777216.0);
    let u2 = f32(draw(i, k, axis, 1u) >> 8u) * (1.0 / 16777216.0);
    return sqrt(-2.0 * log(u1)) * cos(6.2831853071795864 * u2);
}

@compute @workgroup_size(256)
fn split_means(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let d = invocation_from_folded(lid, wid, nwg, WG);
    if d >= params.n {
        return;
    }
    let i = m_route[2u * d];
    let kind = m_route[2u * d + 1u];
    var p = vec3<f32>(m_means[3u * i], m_means[3u * i + 1u], m_means[3u * i + 2u]);
    if kind >= 2u {
        let k = kind - 2u;
        let s = exp(vec3<f32>(m_log_scales[3u * i], m_log_scales[3u * i + 1u], m_log_scales[3u * i + 2u]));
        let z = s * vec3<f32>(normal(i, k, 0u), normal(i, k, 1u), normal(i, k, 2u));
        var q = vec4<f32>(m_quats[4u * i], m_quats[4u * i + 1u], m_quats[4u * i + 2u], m_quats[4u * i + 3u]);
        let len = length(q);
        // A zero quaternion has no rotation (the projection's convention).
        if len > 0.0 {
            q = q / len;
        } else {
            q = vec4<f32>(1.0, 0.0, 0.0, 0.0);
        }
        let w = q.x;
        let x = q.y;
        let y = q.z;
        let zq = q.w;
        let r0 = vec3<f32>(1.0 - 2.0 * (y * y + zq * zq), 2.0 * (x * y - w * zq), 2.0 * (x * zq + w * y));
        let r1 = vec3<f32>(2.0 * (x * y + w * zq), 1.0 - 2.0 * (x * x + zq * zq), 2.0 * (y * zq - w * x));
        let r2 = vec3<f32>(2.0 * (x * zq - w * y), 2.0 * (y * zq + w * x), 1.0 - 2.0 * (x * x + y * y));
        p = p + vec3<f32>(dot(r0, z), dot(r1, z), dot(r2, z));
    }
    m_dst[3u * d] = p.x;
    m_dst[3u * d + 1u] = p.y;
    m_dst[3u * d + 2u] = p.z;
}

@compute @workgroup_size(256)
fn reset_opacity(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    o_logits[i] = min(o_logits[i], params.reset_logit);
    o_m[i] = 0.0;
    o_v[i] = 0.0;
}
