// A layered frame's resolve (`Reprojector::reproject_layered` on the CPU): each layer has been
// warped into its own layer of the plane arrays; here every target pixel sorts the layers'
// fragments by depth and composites them front to back. Where no layer landed, the fill plane
// (older frames, the arrays' last layer) shows, else the background.

// Keep in sync with `CompositeParams` in reproject.rs, field by field.
struct CompositeParams {
    background: vec4f,
    // Layers drawn (1..=MAX), 1 when the fill plane holds fill frames, the fill plane's index.
    count: u32,
    fill: u32,
    fill_layer: u32,
    pad: u32,
};

// Keep in sync with `reprojection::frame::MAX_LAYERS`.
const MAX: u32 = 8u;

// Storage, not uniform: see `P` in reproject.wgsl.
@group(0) @binding(0) var<storage, read> C: CompositeParams;
@group(0) @binding(1) var colors: texture_2d_array<f32>;
@group(0) @binding(2) var depths: texture_depth_2d_array;

@vertex
fn vs_full(@builtin(vertex_index) i: u32) -> @builtin(position) vec4f {
    let uv = vec2f(f32((i << 1u) & 2u), f32(i & 2u));
    return vec4f(uv * 2.0 - 1.0, 0.0, 1.0);
}

struct Resolved {
    @location(0) color: vec4f,
    @builtin(frag_depth) depth: f32,
};

@fragment
fn fs_composite(@builtin(position) pos: vec4f) -> Resolved {
    let p = vec2i(pos.xy);
    var z: array<f32, MAX>;
    var c: array<vec4f, MAX>;
    let n = min(C.count, MAX);
    for (var k = 0u; k < n; k++) {
        z[k] = textureLoad(depths, p, k, 0);
        c[k] = textureLoad(colors, p, k, 0);
    }
    // Insertion sort, nearest first; a plane nothing reached keeps the cleared 1.0.
    for (var i = 1u; i < n; i++) {
        var j = i;
        loop {
            if j == 0u || z[j - 1u] <= z[j] { break; }
            let tz = z[j]; z[j] = z[j - 1u]; z[j - 1u] = tz;
            let tc = c[j]; c[j] = c[j - 1u]; c[j - 1u] = tc;
            j--;
        }
    }
    var o: Resolved;
    o.color = vec4f(0.0);
    o.depth = 1.0;
    for (var k = 0u; k < n; k++) {
        if z[k] < 1.0 {
            o.color += (1.0 - o.color.a) * c[k];
            o.depth = min(o.depth, z[k]);
        }
    }
    if o.depth >= 1.0 && C.fill == 1u {
        let zf = textureLoad(depths, p, C.fill_layer, 0);
        if zf < 1.0 { o.color = textureLoad(colors, p, C.fill_layer, 0); o.depth = zf; }
    }
    if o.depth >= 1.0 { o.color = C.background; }
    return o;
}
