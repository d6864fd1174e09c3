// Point-cloud reprojection of a 2.5D frame (thesis 6.2.1), by vertex pulling: no vertex buffer,
// the vertex index names the source pixel. Only the two source textures change between frames.

// Keep in sync with `Params` in reproject.rs, field by field.
struct Params {
    // Source (x_win, y_win, d, 1) -> target clip space: PR_t · MV_t · W.
    to_clip: mat4x4f,
    // Source (x_win, y_win, d, 1) -> object space relative to the target eye (deferred shading).
    to_eye: mat4x4f,
    // Source window of pixel (0, 0)'s left and top edge, 1 / quantization steps, the side in
    // target pixels of the square a point covers (`warp::point_footprint`: 1 at the same pitch;
    // under 1 for a finer source, `warp::point_reach`: the point marks a pixel only when the
    // pixel's centre lies in that square).
    src: vec4f,
    // Target width, height (pixels), largest quad in pixel centres, this source's z offset
    // (`FartherBy`: a fill frame's points count farther).
    tgt: vec4f,
    // Ambient, diffuse, specular, shininess.
    light: vec4f,
    // Source width, height, 1 when the color is unlit and normals come with it, the least alpha
    // (of 255) a point needs (fill frames: `FILL_MIN_ALPHA`).
    size: vec4u,
    // The depth tests: the mesh's (`DiscontinuityTest`: one surface when k1 * hi - lo <= k0),
    // k0, k1; this source's z scale (`FartherBy`); 1 to keep quads that continue their
    // neighbours' slope (`Reprojector::slopes`), else 0.
    depth: vec4f,
};

// A read-only storage buffer, not a uniform: lavapipe inlines uniform values that steer
// branches into the shader and compiles a variant per distinct value, so a moving camera
// compiled a shader every frame (80 % of the display's time in LLVM, 130 ms a frame).
@group(0) @binding(0) var<storage, read> P: Params;
@group(0) @binding(1) var src_color: texture_2d<f32>;
@group(0) @binding(2) var src_depth: texture_2d<u32>;
@group(0) @binding(3) var src_normals: texture_2d<u32>;

struct VsOut {
    @builtin(position) pos: vec4f,
    // Screen-space linear, as the CPU rasterizer interpolates.
    @location(0) @interpolate(linear) color: vec4f,
};

// Clipped away: outside x and z.
const OFF: vec4f = vec4f(2.0, 2.0, -1.0, 1.0);

struct Warped {
    clip: vec4f,
    d: f32,
    ok: bool,
};

fn warp(col: u32, row: u32) -> Warped {
    let q = textureLoad(src_depth, vec2u(col, row), 0).r;
    let d = (f32(q) - 1.0) * P.src.z;
    let win = vec2f(P.src.x + f32(col) + 0.5, P.src.y - f32(row) - 0.5);
    let c = P.to_clip * vec4f(win, d, 1.0);
    // In front of the near plane and before the far one (clip z in [0, w]), as the CPU rule.
    let ok = q != 0u && c.w > 0.0 && c.z >= 0.0 && c.z <= c.w;
    // A later source yields ties to the first: its points count farther (`FartherBy`).
    let biased = vec4f(c.xy, min(c.z * P.depth.z + P.tgt.w * c.w, c.w), c.w);
    return Warped(biased, d, ok);
}

// x^n by squaring, as `reprojection::shading::pow_int`.
fn pow_int(x: f32, n0: u32) -> f32 {
    var r = 1.0;
    var b = x;
    var n = n0;
    loop {
        if n == 0u { break; }
        if (n & 1u) == 1u { r = r * b; }
        b = b * b;
        n = n >> 1u;
    }
    return r;
}

// The mean normal of an octahedral 12+12-bit direction and 8-bit length
// (`reprojection::shading::decode_normal`); zero for none.
fn decode_normal(code: u32) -> vec3f {
    let qx = code & 0xfffu;
    let qy = (code >> 12u) & 0xfffu;
    if qx == 0u || qy == 0u { return vec3f(0.0); }
    var e = vec2f(f32(qx - 1u), f32(qy - 1u)) / 4094.0 * 2.0 - 1.0;
    let z = 1.0 - abs(e.x) - abs(e.y);
    if z < 0.0 {
        e = (1.0 - abs(e.yx)) * select(vec2f(-1.0), vec2f(1.0), e >= vec2f(0.0));
    }
    return normalize(vec3f(e, z)) * (f32(code >> 24u) / 255.0);
}

// A source pixel's color for the target: as stored, or (deferred) lit for the target eye with
// the headlight model of `reprojection::shading::Shading::light`.
fn color_at(col: u32, row: u32, d: f32) -> vec4f {
    let c = textureLoad(src_color, vec2u(col, row), 0);
    if P.size.z == 0u { return c; }
    let n = decode_normal(textureLoad(src_normals, vec2u(col, row), 0).r);
    if all(n == vec3f(0.0)) { return c; }
    let win = vec2f(P.src.x + f32(col) + 0.5, P.src.y - f32(row) - 0.5);
    let q = P.to_eye * vec4f(win, d, 1.0);
    let v = normalize(q.xyz / q.w);
    let ndl = abs(dot(n, v));
    let k = P.light.x + P.light.y * ndl;
    let spec = P.light.z * pow_int(ndl, u32(P.light.w));
    return vec4f(min(c.rgb * k + c.a * spec, vec3f(c.a)), c.a);
}

// A coarse source's point is drawn once per pixel of its footprint (instance j of k * k moves
// it by whole target pixels, (j % k, j / k) - (k - 1) / 2), as the CPU's `plot_square`.
@vertex
fn vs_points(@builtin(vertex_index) i: u32, @builtin(instance_index) j: u32) -> VsOut {
    let col = i % P.size.x;
    let row = i / P.size.x;
    let w = warp(col, row);
    var o: VsOut;
    o.color = color_at(col, row, w.d);
    var opaque = o.color.a * 255.0 + 0.5 >= f32(P.size.w);
    if P.src.w < 1.0 {
        let off = screen(w.clip);
        let f = abs(off - floor(off) - 0.5);
        opaque = opaque && f.x <= P.src.w * 0.5 && f.y <= P.src.w * 0.5;
    }
    let k = max(u32(P.src.w), 1u);
    let half = f32(k - 1u) * 0.5;
    let shift = vec2f(f32(j % k) - half, f32(j / k) - half);
    // Pixels to clip space: x right, y up (rows grow down).
    let moved = vec4f(w.clip.xy + vec2f(2.0, -2.0) * shift / P.tgt.xy * w.clip.w, w.clip.zw);
    o.pos = select(OFF, moved, w.ok && opaque);
    return o;
}

// Target window x, y (y down, in pixels) of a clip position.
fn screen(c: vec4f) -> vec2f {
    let n = c.xy / c.w;
    return vec2f((n.x + 1.0) * 0.5 * P.tgt.x, (1.0 - n.y) * 0.5 * P.tgt.y);
}

// Whether the pixel-centre box of these screen points is small enough to be surface (a larger one
// is a stretched discontinuity the depth test missed). An empty box draws nothing either way.
fn small(a: vec2f, b: vec2f, c: vec2f, e: vec2f) -> bool {
    let lo = min(min(a, b), min(c, e));
    let hi = max(max(a, b), max(c, e));
    let first = ceil(lo - 0.5);
    let last = floor(hi - 0.5);
    let n = max(last - first + 1.0, vec2f(0.0));
    return n.x * n.y <= P.tgt.z;
}

fn continuous(lo: f32, hi: f32) -> bool {
    return P.depth.y * hi - lo <= P.depth.x;
}

// A source pixel's normalized depth (x), and 1 (y) where it holds a surface; off the frame, none.
fn source_d(col: i32, row: i32) -> vec2f {
    if col < 0 || row < 0 || col >= i32(P.size.x) || row >= i32(P.size.y) { return vec2f(0.0); }
    let q = textureLoad(src_depth, vec2i(col, row), 0).r;
    return vec2f((f32(q) - 1.0) * P.src.z, select(0.0, 1.0, q != 0u));
}

fn pair_continuous(x: f32, y: f32) -> bool {
    return continuous(min(x, y), max(x, y));
}

// `reproject::slope_continues`: the edge p-q within the test, or each end where the slope on
// the other side (po beyond p, qo beyond q) extrapolates it.
fn slope_continues(po: vec2f, p: f32, q: f32, qo: vec2f) -> bool {
    if pair_continuous(p, q) { return true; }
    if po.y == 0.0 || qo.y == 0.0 { return false; }
    return pair_continuous(2.0 * p - po.x, q) && pair_continuous(2.0 * q - qo.x, p);
}

// Whether the quad at (x, y) (its top-left corner), depths a b / c e, is one sloped surface:
// `Ctx::sloped` on the CPU.
fn sloped(x: i32, y: i32, a: f32, b: f32, c: f32, e: f32) -> bool {
    return slope_continues(source_d(x - 1, y), a, b, source_d(x + 2, y))
        && slope_continues(source_d(x - 1, y + 1), c, e, source_d(x + 2, y + 1))
        && slope_continues(source_d(x, y - 1), a, c, source_d(x, y + 2))
        && slope_continues(source_d(x + 1, y - 1), b, e, source_d(x + 1, y + 2));
}

// The hole-reducing mesh: each 2x2 block of source pixels is two triangles (a b / c e), dropped at
// depth discontinuities; with one corner missing, the other three make one triangle.
@vertex
fn vs_mesh(@builtin(vertex_index) i: u32) -> VsOut {
    let quad = i / 6u;
    let tri = (i % 6u) / 3u;
    let corner = i % 3u;
    let qw = P.size.x - 1u;
    let qx = quad % qw;
    let qy = quad / qw;
    var px = array<vec2u, 4>(vec2u(qx, qy), vec2u(qx + 1u, qy), vec2u(qx, qy + 1u), vec2u(qx + 1u, qy + 1u));
    var w: array<Warped, 4>;
    var n_ok = 0u;
    var missing = 4u;
    for (var k = 0u; k < 4u; k++) {
        w[k] = warp(px[k].x, px[k].y);
        if w[k].ok { n_ok++; } else { missing = k; }
    }
    // Corner indices of this triangle (a = 0, b = 1, c = 2, e = 3).
    var ids = vec3u(0u, 1u, 2u);
    var draw = false;
    if n_ok == 4u {
        ids = select(vec3u(0u, 1u, 2u), vec3u(1u, 3u, 2u), tri == 1u);
        draw = true;
    } else if n_ok == 3u {
        draw = (missing == 0u && tri == 1u) || (missing != 0u && tri == 0u);
        if missing == 0u { ids = vec3u(1u, 3u, 2u); }
        if missing == 1u { ids = vec3u(0u, 3u, 2u); }
        if missing == 2u { ids = vec3u(0u, 1u, 3u); }
    }
    if draw {
        let sa = screen(w[ids.x].clip);
        let sb = screen(w[ids.y].clip);
        let sc = screen(w[ids.z].clip);
        let da = w[ids.x].d;
        let db = w[ids.y].d;
        let dc = w[ids.z].d;
        var whole = n_ok == 4u && continuous(min(min(w[0].d, w[1].d), min(w[2].d, w[3].d)),
                                             max(max(w[0].d, w[1].d), max(w[2].d, w[3].d)));
        if n_ok == 4u && !whole && P.depth.w > 0.5 {
            whole = sloped(i32(qx), i32(qy), w[0].d, w[1].d, w[2].d, w[3].d);
        }
        if whole {
            // A continuous quad is judged by its whole box, as the CPU does.
            draw = small(screen(w[0].clip), screen(w[1].clip), screen(w[2].clip), screen(w[3].clip));
        } else {
            draw = continuous(min(min(da, db), dc), max(max(da, db), dc)) && small(sa, sb, sc, sc);
        }
    }
    let k = ids[corner];
    var o: VsOut;
    o.pos = select(OFF, w[k].clip, draw);
    o.color = color_at(px[k].x, px[k].y, w[k].d);
    return o;
}

@fragment
fn fs(v: VsOut) -> @location(0) vec4f {
    return v.color;
}
