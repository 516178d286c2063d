// ORB keypoint selection on the device: of each pyramid level's NMS
// survivors, keep the strongest `budget`, at most ceil(budget / cells) per
// grid cell first, then the strongest of the rest — exactly the CPU
// reference `orb_select::select_reference` — so the survivors never leave
// the device and description runs straight after detection.
//
// One workgroup per level, all levels in one dispatch (a face's pyramid, or
// many faces'). A level's survivors are a slice of two shared arrays
// (row-major pixel index, f32 score bits), as compaction leaves them; their
// count is on the device (`counts`), so the workgroup reads it rather than
// the host waiting for it. The slice is sorted in place (strongest first,
// ties by pixel index, corners too near the border last), then scanned in
// 256-wide chunks in that order: a corner's rank within its cell is the
// cell's running total plus the earlier lanes of the chunk in the same cell.
// The sort is a bitonic network whose steps all put the lesser element
// first, so a power-of-two padding is virtual: a pair reaching past the
// count is already in order and never touched.
//
// Output per level, at `out_offset`: `budget` slots of (x, y) and score
// bits, the kept corners first in selection order, the unused slots zero;
// `out_counts[level]` says how many are kept.

const WG: u32 = 256u;
// Cells per level: grid <= 32 (OrbParams validates it), one counter each.
const MAX_CELLS: u32 = 1024u;
// Set on a survivor's index word once it is chosen by its cell's quota.
const CHOSEN: u32 = 0x80000000u;
const NO_CELL: u32 = 0xffffffffu;

struct Params {
    levels: u32, // workgroups that have a level
    grid: u32,   // cells per side
    edge: u32,   // corners nearer than this to a border are dropped
    _pad0: u32,
}

// One pyramid level's slice of the survivor arrays and of the outputs.
struct Level {
    survivors: u32,  // first survivor of the level in indices / scores
    capacity: u32,   // survivors the slice can hold (the count is clamped to it)
    width: u32,
    height: u32,
    budget: u32,     // output slots, and the most corners kept
    out_offset: u32, // first output slot of the level
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<storage, read> counts: array<u32>;
@group(0) @binding(3) var<storage, read_write> indices: array<u32>; // sorted in place
@group(0) @binding(4) var<storage, read_write> scores: array<u32>;  // sorted in place
@group(0) @binding(5) var<storage, read_write> out_positions: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> out_scores: array<u32>;
@group(0) @binding(7) var<storage, read_write> out_counts: array<u32>;

var<workgroup> cell_taken: array<atomic<u32>, 1024>;
var<workgroup> lane_a: array<u32, 256>;
var<workgroup> lane_b: array<u32, 256>;
var<workgroup> tally: atomic<u32>;
var<workgroup> broadcast: u32;

// f32 bits as an unsigned key in IEEE total order (Rust's `total_cmp`).
fn ordered(bits: u32) -> u32 {
    if (bits & 0x80000000u) != 0u {
        return ~bits;
    }
    return bits | 0x80000000u;
}

fn inside(index: u32, lv: Level) -> bool {
    let x = index % lv.width;
    let y = index / lv.width;
    let e = params.edge;
    return x >= e && y >= e && x + e < lv.width && y + e < lv.height;
}

fn cell_of(index: u32, lv: Level) -> u32 {
    let x = index % lv.width;
    let y = index / lv.width;
    return (y * params.grid / lv.height) * params.grid + x * params.grid / lv.width;
}

// Whether survivor (ia, sa) goes before (ib, sb).
fn before(ia: u32, sa: u32, ib: u32, sb: u32, lv: Level) -> bool {
    let ina = inside(ia, lv);
    if ina != inside(ib, lv) {
        return ina;
    }
    let ka = ordered(sa);
    let kb = ordered(sb);
    if ka != kb {
        return ka > kb;
    }
    return ia < ib;
}

// Inclusive scan of lane_a and lane_b across the workgroup, in place.
fn scan_lanes(lid: u32) {
    for (var offset = 1u; offset < WG; offset = offset * 2u) {
        var a = 0u;
        var b = 0u;
        if lid >= offset {
            a = lane_a[lid - offset];
            b = lane_b[lid - offset];
        }
        workgroupBarrier();
        lane_a[lid] = lane_a[lid] + a;
        lane_b[lid] = lane_b[lid] + b;
        workgroupBarrier();
    }
}

@compute @workgroup_size(256)
fn select_corners(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let level = workgroup_from_folded(wid, nwg);
    if level >= params.levels {
        return;
    }
    let lv = levels[level];
    let n = min(counts[level], lv.capacity);
    let base = lv.survivors;

    // 1. Sort the level's survivors.
    var size = 1u;
    while size < n {
        size = size * 2u;
    }
    for (var k = 2u; k <= size; k = k * 2u) {
        for (var j = k / 2u; j > 0u; j = j / 2u) {
            for (var t = lid; t < size / 2u; t = t + WG) {
                let lo = 2u * j * (t / j) + t % j;
                var hi = lo + j;
                if j == k / 2u {
                    hi = lo ^ (k - 1u); // the flip: every block ends up ascending
                }
                if hi < n {
                    let ia = indices[base + lo];
                    let sa = scores[base + lo];
                    let ib = indices[base + hi];
                    let sb = scores[base + hi];
                    if before(ib, sb, ia, sa, lv) {
                        indices[base + lo] = ib;
                        scores[base + lo] = sb;
                        indices[base + hi] = ia;
                        scores[base + hi] = sa;
                    }
                }
            }
            storageBarrier();
        }
    }

    // 2. Corners inside the border (they sorted first).
    if lid == 0u {
        atomicStore(&tally, 0u);
    }
    let cells = min(params.grid * params.grid, MAX_CELLS);
    for (var c = lid; c < cells; c = c + WG) {
        atomicStore(&cell_taken[c], 0u);
    }
    workgroupBarrier();
    var mine = 0u;
    for (var e = lid; e < n; e = e + WG) {
        mine = mine + u32(inside(indices[base + e], lv));
    }
    atomicAdd(&tally, mine);
    workgroupBarrier();
    if lid == 0u {
        broadcast = atomicLoad(&tally);
        atomicStore(&tally, 0u);
    }
    let n_inside = workgroupUniformLoad(&broadcast);

    // 3. More than the budget: each cell's quota, in sorted order.
    let quota = (lv.budget + cells - 1u) / cells;
    let spreading = n_inside > lv.budget;
    if spreading {
        for (var chunk = 0u; chunk < n_inside; chunk = chunk + WG) {
            let e = chunk + lid;
            var cell = NO_CELL;
            if e < n_inside {
                cell = cell_of(indices[base + e], lv);
            }
            lane_a[lid] = cell;
            workgroupBarrier();
            if e < n_inside {
                var rank = atomicLoad(&cell_taken[cell]);
                for (var l = 0u; l < lid; l = l + 1u) {
                    rank = rank + u32(lane_a[l] == cell);
                }
                if rank < quota {
                    indices[base + e] = indices[base + e] | CHOSEN;
                    atomicAdd(&tally, 1u);
                }
            }
            workgroupBarrier();
            if e < n_inside {
                atomicAdd(&cell_taken[cell], 1u);
            }
            workgroupBarrier();
        }
    }
    workgroupBarrier();
    if lid == 0u {
        broadcast = select(n_inside, atomicLoad(&tally), spreading);
    }
    let chosen_total = workgroupUniformLoad(&broadcast);

    // 4. Output slots: the chosen in order, then the rest in order, up to
    // the budget (all of them, in order, when within the budget).
    var chosen_before = 0u;
    var rest_before = 0u;
    for (var chunk = 0u; chunk < n_inside; chunk = chunk + WG) {
        let e = chunk + lid;
        var word = 0u;
        var chosen = 0u;
        var rest = 0u;
        if e < n_inside {
            word = indices[base + e];
            chosen = select(1u, word >> 31u, spreading);
            rest = 1u - chosen;
        }
        lane_a[lid] = chosen;
        lane_b[lid] = rest;
        workgroupBarrier();
        scan_lanes(lid);
        if e < n_inside {
            var slot = chosen_total + rest_before + lane_b[lid] - 1u;
            if chosen == 1u {
                slot = chosen_before + lane_a[lid] - 1u;
            }
            if slot < lv.budget {
                let index = word & ~CHOSEN;
                out_positions[lv.out_offset + slot] = vec2<u32>(index % lv.width, index / lv.width);
                out_scores[lv.out_offset + slot] = scores[base + e];
            }
        }
        chosen_before = chosen_before + lane_a[WG - 1u];
        rest_before = rest_before + lane_b[WG - 1u];
        workgroupBarrier();
    }

    let kept = min(n_inside, lv.budget);
    for (var s = kept + lid; s < lv.budget; s = s + WG) {
        out_positions[lv.out_offset + s] = vec2<u32>(0u, 0u);
        out_scores[lv.out_offset + s] = 0u;
    }
    if lid == 0u {
        out_counts[level] = kept;
    }
}
