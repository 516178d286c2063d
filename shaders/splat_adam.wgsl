// One Adam step over a flat f32 parameter buffer, in place (host:
// src/kernels/splat_adam.rs). One invocation per parameter:
//
//   g  = clamp(grad, -GRAD_LIMIT, GRAD_LIMIT)
//   m  = beta1 m + (1 - beta1) g
//   v  = beta2 v + (1 - beta2) g g
//   p -= (lr / bias1) m / (sqrt(v) / bias2_sqrt + eps)
//
// A float whose gradient is NaN or ±inf is not stepped (p, m and v keep
// their values) and is counted in nonfinite[params.counter]: one broken
// gradient then costs that float one step instead of spreading NaN into the
// parameter and, through the next renders, into every Gaussian it overlaps.
// The host reads the counters back with the loss and reports them.
//
// PyTorch's order of operations (the original 3DGS trains with
// torch.optim.Adam). The bias corrections 1 - beta^step are computed by the
// host in f64 from the step counter and passed in the uniform with the
// learning rate, so a training loop changes only the uniform between steps.

const WG: u32 = 256u;
// |g| beyond this is clamped: (1 - beta2) g² then stays far inside f32
// (1e33), so v never becomes +inf (which would freeze the parameter).
const GRAD_LIMIT: f32 = 1e18;

struct Params {
    // Floats in each of param, grad, m and v.
    len: u32,
    // The Adam step these corrections are for, counting from 1.
    step: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    // 1 - beta1^step.
    bias1: f32,
    // sqrt(1 - beta2^step).
    bias2_sqrt: f32,
    // Which counter of `nonfinite` this group's skipped floats go to.
    counter: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;
@group(0) @binding(5) var<storage, read_write> nonfinite: array<atomic<u32>>;

// NaN and ±inf have every exponent bit set. (A bit test, not `x != x`,
// which a compiler may fold away under fast-math assumptions.)
fn is_finite_f32(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

@compute @workgroup_size(256)
fn step(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.len {
        return;
    }
    let raw = grad[i];
    if !is_finite_f32(raw) {
        atomicAdd(&nonfinite[params.counter], 1u);
        return;
    }
    let g = clamp(raw, -GRAD_LIMIT, GRAD_LIMIT);
    let m1 = params.beta1 * m[i] + (1.0 - params.beta1) * g;
    let v1 = params.beta2 * v[i] + (1.0 - params.beta2) * g * g;
    m[i] = m1;
    v[i] = v1;
    let denom = sqrt(v1) / params.bias2_sqrt + params.eps;
    param[i] = param[i] - (params.lr / params.bias1) * m1 / denom;
}
