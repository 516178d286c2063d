// Helpers shared by every kernel, prepended to each shaders/NAME.wgsl when
// it is compiled (build.rs generates the prepended source and the Rust side
// of each interface). Only pure functions live here: no bindings, no
// `params`, no workgroup memory, so prepending cannot change a shader's
// interface, and a shader that does not call one pays nothing.

// Workgroup index of a folded dispatch: grids over 65,535 workgroups are
// folded over x and y by the host (`gpu::fold_workgroups`), so this is the
// group's position in the unfolded, one-dimensional grid.
fn workgroup_from_folded(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Global invocation index of a folded dispatch of `wg`-wide workgroups.
fn invocation_from_folded(lid: u32, wid: vec3<u32>, nwg: vec3<u32>, wg: u32) -> u32 {
    return workgroup_from_folded(wid, nwg) * wg + lid;
}

// RGBA8 packed little-endian in a u32 (r in the low byte), the layout of
// `image::RgbaImage` bytes cast to u32, as floats in 0..255.
fn unpack_rgba(p: u32) -> vec4<f32> {
    return vec4<f32>(f32(p & 0xffu), f32((p >> 8u) & 0xffu), f32((p >> 16u) & 0xffu), f32(p >> 24u));
}

// The inverse of unpack_rgba, rounding half up and saturating to 0..255.
fn pack_rgba(c: vec4<f32>) -> u32 {
    let q = vec4<u32>(clamp(floor(c + vec4<f32>(0.5)), vec4<f32>(0.0), vec4<f32>(255.0)));
    return q.x | (q.y << 8u) | (q.z << 16u) | (q.w << 24u);
}

// Byte `i` of a u8 image stored four pixels per u32 (pixel i in byte i % 4
// of word i / 4): callers index the word, this picks the byte.
fn byte_of_word(word: u32, i: u32) -> u32 {
    return (word >> ((i & 3u) * 8u)) & 0xffu;
}

// Integer voxel of a point for a grid of voxel 1 / inv_voxel.
fn voxel_of(p: vec3<f32>, inv_voxel: f32) -> vec3<i32> {
    return vec3<i32>(floor(p * inv_voxel));
}

// Teschner et al.'s spatial hash of a voxel in wrapping u32 arithmetic,
// masked to a power-of-two table. voxel_grid builds its table with this and
// icp queries that table with it, so the two cannot disagree.
fn voxel_slot(v: vec3<i32>, table_mask: u32) -> u32 {
    let h = (u32(v.x) * 73856093u) ^ (u32(v.y) * 19349663u) ^ (u32(v.z) * 83492791u);
    return h & table_mask;
}
