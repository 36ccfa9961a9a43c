// The flat index of a dispatch linearised over x and y: the host's `grid` splits n workgroups
// into [min(n, 65535), ceil(n / 65535)] and passes the first as `grid_x`.

// the invocation index of a 64-wide workgroup grid
fn invocation_index(gid: vec3<u32>, grid_x: u32) -> u32 {
    return gid.y * grid_x * 64u + gid.x;
}

// the workgroup index (one workgroup per row or block)
fn workgroup_index(wg: vec3<u32>, grid_x: u32) -> u32 {
    return wg.y * grid_x + wg.x;
}
