// A layered frame's resolve (`Reprojector::reproject_layered` on the CPU): each layer has been
// warped into its own color and depth plane; here every target pixel sorts the layers'
// fragments by depth and composites them front to back. Where no layer landed, the fill plane
// (older frames) shows, else the background.

// Keep in sync with `CompositeParams` in reproject.rs, field by field.
struct CompositeParams {
    background: vec4f,
    // Layers drawn (1..=4), 1 when the fill plane holds fill frames.
    count: u32,
    fill: u32,
    pad: vec2u,
};

@group(0) @binding(0) var<uniform> C: CompositeParams;
@group(0) @binding(1) var c0: texture_2d<f32>;
@group(0) @binding(2) var c1: texture_2d<f32>;
@group(0) @binding(3) var c2: texture_2d<f32>;
@group(0) @binding(4) var c3: texture_2d<f32>;
@group(0) @binding(5) var d0: texture_depth_2d;
@group(0) @binding(6) var d1: texture_depth_2d;
@group(0) @binding(7) var d2: texture_depth_2d;
@group(0) @binding(8) var d3: texture_depth_2d;
@group(0) @binding(9) var cf: texture_2d<f32>;
@group(0) @binding(10) var df: texture_depth_2d;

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
    var z = array<f32, 4>(1.0, 1.0, 1.0, 1.0);
    var c: array<vec4f, 4>;
    z[0] = textureLoad(d0, p, 0);
    c[0] = textureLoad(c0, p, 0);
    if C.count > 1u { z[1] = textureLoad(d1, p, 0); c[1] = textureLoad(c1, p, 0); }
    if C.count > 2u { z[2] = textureLoad(d2, p, 0); c[2] = textureLoad(c2, p, 0); }
    if C.count > 3u { z[3] = textureLoad(d3, p, 0); c[3] = textureLoad(c3, p, 0); }
    // Insertion sort of four, nearest first; a plane nothing reached keeps the cleared 1.0.
    for (var i = 1; i < 4; i++) {
        var j = i;
        loop {
            if j == 0 || z[j - 1] <= z[j] { break; }
            let tz = z[j]; z[j] = z[j - 1]; z[j - 1] = tz;
            let tc = c[j]; c[j] = c[j - 1]; c[j - 1] = tc;
            j--;
        }
    }
    var o: Resolved;
    o.color = vec4f(0.0);
    o.depth = z[0];
    for (var i = 0; i < 4; i++) {
        if z[i] < 1.0 { o.color += (1.0 - o.color.a) * c[i]; }
    }
    if z[0] >= 1.0 && C.fill == 1u {
        let zf = textureLoad(df, p, 0);
        if zf < 1.0 { o.color = textureLoad(cf, p, 0); o.depth = zf; }
    }
    if o.depth >= 1.0 { o.color = C.background; }
    return o;
}
