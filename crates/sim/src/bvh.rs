//! A bounding volume hierarchy over a world's solids: binned surface-area-heuristic build,
//! flattened depth-first, near child first traversal; and, for tiles of primary rays, the
//! solids a tile's frustum can see ([`Bvh::candidates`]).
//!
//! Every query returns the nearest hit, and of hits at exactly the same distance (coplanar
//! faces: a door set in its wall) the solid of lowest index, whatever order the solids were
//! tested in: what testing every solid in index order finds. The per-ray traversal and the
//! tile lists therefore give the same pixels.

use crate::geom::{Aabb, Hit, Ray, Shape};

#[derive(Debug, Clone, Copy)]
struct Node {
    bounds: Aabb,
    /// Leaf: first primitive index in `order`; inner: index of the second child (the first
    /// child follows the node).
    start_or_right: u32,
    /// Primitives in a leaf; 0 for an inner node.
    count: u32,
    /// Split axis of an inner node (which child is nearer depends on the ray's sign).
    axis: u8,
}

/// A node of the 4-wide hierarchy that rays traverse: the bounds of up to four children in
/// lanes (structure of arrays, so one SIMD operation tests all four).
#[derive(Debug, Clone, Copy)]
struct Wide {
    /// `min[axis][lane]`, `max[axis][lane]`.
    min: [[f32; 4]; 3],
    max: [[f32; 4]; 3],
    /// Inner child: index of its wide node; leaf: first primitive in `order`.
    child: [u32; 4],
    /// Primitives in a leaf lane (0 in an inner lane).
    count: [u32; 4],
    /// Bit per lane: a child is there.
    valid_bits: u32,
    /// Bit per lane: the child is a leaf.
    leaf_bits: u32,
}

/// Working memory of a traversal, kept by the caller across rays.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    stack: Vec<(u32, f32)>,
    /// The shape the previous ray hit.
    pub hint: Option<usize>,
}

/// The hierarchy; primitives are referred to by their index in the slice it was built on.
/// Built as a binary tree by the surface-area heuristic, then collapsed into a 4-wide tree.
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<Node>,
    wide: Vec<Wide>,
    order: Vec<u32>,
}

const LEAF: usize = 1;
const BINS: usize = 32;

impl Bvh {
    pub fn build(shapes: &[Shape]) -> Bvh {
        let bounds: Vec<Aabb> = shapes.iter().map(Shape::bounds).collect();
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len().max(1));
        let mut wide = Vec::new();
        if !shapes.is_empty() {
            build_node(&bounds, &mut order, 0, shapes.len(), &mut nodes);
            collapse(&nodes, 0, &mut wide);
        }
        Bvh { nodes, wide, order }
    }

    /// The nearest hit among `shapes` (the slice the hierarchy was built on) before `t_max`,
    /// with the index of the shape hit.
    pub fn intersect(&self, shapes: &[Shape], ray: &Ray, t_max: f32) -> Option<(Hit, usize)> {
        self.intersect_with(shapes, ray, t_max, &mut Scratch::default())
    }

    /// [`Bvh::intersect`] with reused working memory; tests the shape of `scratch.hint`
    /// first and leaves the shape hit there: neighbouring pixels mostly see the same shape,
    /// and a near hit found at once prunes every subtree behind it.
    #[inline(always)]
    pub fn intersect_with(
        &self,
        shapes: &[Shape],
        ray: &Ray,
        t_max: f32,
        scratch: &mut Scratch,
    ) -> Option<(Hit, usize)> {
        if self.wide.is_empty() {
            return None;
        }
        let o = [ray.origin.x, ray.origin.y, ray.origin.z];
        let inv = [ray.inv.x, ray.inv.y, ray.inv.z];
        let mut best = Nearest::new(t_max);
        if let Some(h) = scratch.hint {
            best.test(shapes, h, ray);
        }
        let stack = &mut scratch.stack;
        stack.clear();
        stack.push((0u32, 0f32));
        while let Some((ni, t_enter)) = stack.pop() {
            // (Not `>=`: a solid of lower index may still tie at exactly `t`.)
            if t_enter > best.t {
                continue;
            }
            let n = &self.wide[ni as usize];
            let (t0, mask) = enter4(n, &o, &inv, best.t);
            // Leaves first (they shorten best.t)...
            let mut leaves = mask & n.leaf_bits;
            while leaves != 0 {
                let lane = leaves.trailing_zeros() as usize;
                leaves &= leaves - 1;
                let s = n.child[lane] as usize;
                for &p in &self.order[s..s + n.count[lane] as usize] {
                    best.test(shapes, p as usize, ray);
                }
            }
            // ...then inner children on the stack far to near, so the nearest comes next.
            let mut inner = mask & !n.leaf_bits;
            let base = stack.len();
            while inner != 0 {
                let lane = inner.trailing_zeros() as usize;
                inner &= inner - 1;
                if t0[lane] <= best.t {
                    let item = (n.child[lane], t0[lane]);
                    // Insertion into the (at most four) new entries, farthest at the bottom.
                    let mut j = stack.len();
                    stack.push(item);
                    while j > base && stack[j - 1].1 < item.1 {
                        stack[j] = stack[j - 1];
                        j -= 1;
                    }
                    stack[j] = item;
                }
            }
        }
        let best = best.hit;
        scratch.hint = best.map(|b| b.1);
        best
    }

    /// The solids that rays of the tile `f` can hit before `t_max`, into `out`, nearest
    /// possible hit first (`Candidate::near`). Leaves whose box lies wholly outside one of
    /// the frustum's planes, behind the camera or beyond `t_max` are left out; `stack` is
    /// working memory.
    pub fn candidates(
        &self,
        f: &Frustum,
        t_max: f32,
        out: &mut Vec<Candidate>,
        stack: &mut Vec<u32>,
    ) {
        out.clear();
        if self.wide.is_empty() {
            return;
        }
        stack.clear();
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let n = &self.wide[ni as usize];
            let (near, mut mask) = frustum4(n, f, t_max);
            while mask != 0 {
                let lane = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                if n.leaf_bits & (1 << lane) == 0 {
                    stack.push(n.child[lane]);
                    continue;
                }
                let s = n.child[lane] as usize;
                for &p in &self.order[s..s + n.count[lane] as usize] {
                    out.push(Candidate {
                        min: [0, 1, 2].map(|a| n.min[a][lane]),
                        max: [0, 1, 2].map(|a| n.max[a][lane]),
                        near: near[lane],
                        shape: p,
                    });
                }
            }
        }
        out.sort_unstable_by(|a, b| a.near.total_cmp(&b.near).then(a.shape.cmp(&b.shape)));
    }

    /// The nearest hit of `ray` among `shapes` before `t_max` when the ray belongs to the
    /// tile whose [`Bvh::candidates`] are `cands`: the same answer as
    /// [`Bvh::intersect_with`], which `scratch.hint` serves the same way.
    #[inline(always)]
    pub fn intersect_candidates(
        shapes: &[Shape],
        cands: &[Candidate],
        ray: &Ray,
        t_max: f32,
        scratch: &mut Scratch,
    ) -> Option<(Hit, usize)> {
        let mut best = Nearest::new(t_max);
        if let Some(h) = scratch.hint {
            best.test(shapes, h, ray);
        }
        let o = [ray.origin.x, ray.origin.y, ray.origin.z];
        let inv = [ray.inv.x, ray.inv.y, ray.inv.z];
        for c in cands {
            if c.near > best.t {
                break;
            }
            // The leaf's box first (as the traversal tests it): most of a tile's rays miss
            // most of its solids.
            let mut t0 = 0.0f32;
            let mut t1 = best.t;
            for a in 0..3 {
                let ta = (c.min[a] - o[a]) * inv[a];
                let tb = (c.max[a] - o[a]) * inv[a];
                // NaN (0 · inf) goes to the first operand and is dropped, as in `enter4`.
                let (lo, hi) = (if ta < tb { ta } else { tb }, if ta > tb { ta } else { tb });
                t0 = if lo > t0 { lo } else { t0 };
                t1 = if hi < t1 { hi } else { t1 };
            }
            if t0 <= t1 {
                best.test(shapes, c.shape as usize, ray);
            }
        }
        let best = best.hit;
        scratch.hint = best.map(|b| b.1);
        best
    }

    /// Number of nodes (for tests and statistics).
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Depth of the deepest leaf.
    pub fn depth(&self) -> usize {
        fn rec(nodes: &[Node], i: usize) -> usize {
            let n = &nodes[i];
            if n.count > 0 {
                1
            } else {
                1 + rec(nodes, i + 1).max(rec(nodes, n.start_or_right as usize))
            }
        }
        if self.nodes.is_empty() {
            0
        } else {
            rec(&self.nodes, 0)
        }
    }
}

/// The nearest hit so far, with the lowest-index rule for exact ties.
struct Nearest {
    /// Distance to beat (a tie counts when the solid's index is below `tie`).
    t: f32,
    tie: usize,
    hit: Option<(Hit, usize)>,
}

impl Nearest {
    #[inline(always)]
    fn new(t_max: f32) -> Self {
        // Nothing hit yet: only hits strictly before t_max count.
        Self {
            t: t_max,
            tie: 0,
            hit: None,
        }
    }

    /// Tests solid `i`.
    #[inline(always)]
    fn test(&mut self, shapes: &[Shape], i: usize, ray: &Ray) {
        // The shape accepts t < limit: at most best.t for a lower index, below it otherwise.
        let limit = if i < self.tie {
            self.t.next_up()
        } else {
            self.t
        };
        if let Some(h) = shapes[i].intersect(ray, limit) {
            self.t = h.t;
            self.tie = i;
            self.hit = Some((h, i));
        }
    }
}

/// A tile of primary rays `origin + t · dir` from one origin: every ray of it lies inside the
/// four side planes through `origin` (a point p is inside when `n · (p − origin) >= 0` for
/// each inward normal n), its directions have camera-frame z = 1, so that t is the depth
/// `forward · (p − origin)`, and each world component of them lies in `dir_min ..= dir_max`.
#[derive(Debug, Clone, Copy)]
pub struct Frustum {
    pub origin: [f32; 3],
    pub planes: [[f32; 3]; 4],
    /// The optical axis (unit).
    pub forward: [f32; 3],
    pub dir_min: [f32; 3],
    pub dir_max: [f32; 3],
}

/// A solid a tile may see ([`Bvh::candidates`]).
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    /// Its leaf's box (padded as the traversal's).
    pub min: [f32; 3],
    pub max: [f32; 3],
    /// No ray of the tile hits it before this distance: the box's nearest depth, less a
    /// margin for rounding.
    pub near: f32,
    pub shape: u32,
}

/// For the four child boxes of a wide node: a lower bound of the depth at which a ray of `f`
/// can meet each, and a bit mask of the lanes the frustum may see before `t_max`.
// Lanes and axes index several arrays at once.
#[allow(clippy::needless_range_loop)]
#[inline]
fn frustum4(n: &Wide, f: &Frustum, t_max: f32) -> ([f32; 4], u32) {
    let o = &f.origin;
    // n · (v − o) at the box corner v farthest along n (`pos`) or against it.
    let extreme = |dir: &[f32; 3], pos: bool, l: usize| {
        let mut s = 0.0f32;
        for a in 0..3 {
            let hi = (dir[a] >= 0.0) == pos;
            let v = if hi { n.max[a][l] } else { n.min[a][l] };
            s += dir[a] * (v - o[a]);
        }
        s
    };
    let mut near = [0.0f32; 4];
    let mut mask = 0u32;
    for l in 0..4 {
        let mut seen = f.planes.iter().all(|p| extreme(p, true, l) >= 0.0);
        let (z0, z1) = (extreme(&f.forward, false, l), extreme(&f.forward, true, l));
        seen &= z1 >= 0.0;
        // The slabs: a ray from outside slab a enters it at (face − o) / dir[a], which for
        // the tile's directions is at least the value at the extreme dir[a] of the right
        // sign; with none of that sign no ray of the tile gets in. A box along a corridor
        // wall starts behind the camera (z0 < 0) but is far for most tiles.
        let mut enter = z0;
        for a in 0..3 {
            let (lo, hi) = (n.min[a][l] - o[a], n.max[a][l] - o[a]);
            if lo > 0.0 {
                seen &= f.dir_max[a] > 0.0;
                enter = enter.max(lo / f.dir_max[a]);
            } else if hi < 0.0 {
                seen &= f.dir_min[a] < 0.0;
                enter = enter.max(hi / f.dir_min[a]);
            }
        }
        // Rounding of the rays' directions and of the shapes' own tests: a relative 1e-4 is
        // far more than either (about 1e-6).
        near[l] = enter - 1e-4 * (1.0 + enter.abs());
        mask |= ((seen && near[l] < t_max) as u32) << l;
    }
    (near, mask & n.valid_bits)
}

/// Entry distances into the four child boxes of a wide node within `[0, t_max)` and a bit
/// mask of the lanes entered; written lane-wise so the compiler keeps it in SIMD registers.
#[inline(always)]
fn enter4(n: &Wide, o: &[f32; 3], inv: &[f32; 3], t_max: f32) -> ([f32; 4], u32) {
    let mut t0 = [0.0f32; 4];
    let mut t1 = [t_max; 4];
    for a in 0..3 {
        for l in 0..4 {
            let ta = (n.min[a][l] - o[a]) * inv[a];
            let tb = (n.max[a][l] - o[a]) * inv[a];
            // `if a < b {a} else {b}` is one minps; f32::min's NaN rules cost four
            // instructions. A NaN (0 · inf) goes to the first operand and is dropped by
            // the accumulation, whose running value is the second operand.
            let (lo, hi) = (if ta < tb { ta } else { tb }, if ta > tb { ta } else { tb });
            t0[l] = if lo > t0[l] { lo } else { t0[l] };
            t1[l] = if hi < t1[l] { hi } else { t1[l] };
        }
    }
    let mut mask = 0;
    for l in 0..4 {
        mask |= ((t0[l] <= t1[l]) as u32) << l;
    }
    (t0, mask & n.valid_bits)
}

/// Collapses binary node `i` into a wide node: its children, with the inner child of largest
/// surface opened up until there are four; returns the wide node's index.
fn collapse(nodes: &[Node], i: usize, out: &mut Vec<Wide>) -> u32 {
    let mut kids: Vec<usize> = if nodes[i].count > 0 {
        vec![i]
    } else {
        vec![i + 1, nodes[i].start_or_right as usize]
    };
    while kids.len() < 4 {
        let open = kids
            .iter()
            .enumerate()
            .filter(|(_, k)| nodes[**k].count == 0)
            .max_by(|a, b| {
                nodes[*a.1]
                    .bounds
                    .surface()
                    .total_cmp(&nodes[*b.1].bounds.surface())
            })
            .map(|(j, _)| j);
        let Some(j) = open else { break };
        let k = kids.swap_remove(j);
        kids.push(k + 1);
        kids.push(nodes[k].start_or_right as usize);
    }
    let idx = out.len();
    out.push(Wide {
        min: [[0.0; 4]; 3],
        max: [[0.0; 4]; 3],
        child: [0; 4],
        count: [0; 4],
        valid_bits: 0,
        leaf_bits: 0,
    });
    for (lane, &k) in kids.iter().enumerate() {
        let b = nodes[k].bounds;
        let (child, count) = if nodes[k].count > 0 {
            (nodes[k].start_or_right, nodes[k].count)
        } else {
            (collapse(nodes, k, out), 0)
        };
        let w = &mut out[idx];
        // Padded outwards: a ray lying exactly in a face's plane (a zero direction
        // component, so 0 · inf = NaN in the slab test) is then strictly inside the padded
        // slab and sees the infinite interval it should; the shape's own test decides.
        let pad = |x: f32| 1e-4 + x.abs() * 1e-6;
        for a in 0..3 {
            w.min[a][lane] = b.min[a] - pad(b.min[a]);
            w.max[a][lane] = b.max[a] + pad(b.max[a]);
        }
        w.child[lane] = child;
        w.count[lane] = count;
        w.valid_bits |= 1 << lane;
        if count > 0 {
            w.leaf_bits |= 1 << lane;
        }
    }
    idx as u32
}

#[inline]
fn bin(b: &Aabb, axis: usize, lo: f32, scale: f32) -> usize {
    (((b.centre()[axis] - lo) * scale) as usize).min(BINS - 1)
}

// `axis` indexes several per-axis arrays at once.
#[allow(clippy::needless_range_loop)]
fn build_node(
    bounds: &[Aabb],
    order: &mut [u32],
    start: usize,
    end: usize,
    nodes: &mut Vec<Node>,
) -> usize {
    let idx = nodes.len();
    let mut bb = Aabb::EMPTY;
    let mut cb = Aabb::EMPTY;
    for &p in &order[start..end] {
        let b = &bounds[p as usize];
        bb = bb.union(b);
        let c = b.centre();
        cb = cb.union(&Aabb::new(c, c));
    }
    nodes.push(Node {
        bounds: bb,
        start_or_right: start as u32,
        count: (end - start) as u32,
        axis: 0,
    });
    let n = end - start;
    if n <= LEAF {
        return idx;
    }
    // Binned SAH over all three axes (32 bins each); the cheapest split wins.
    let ext = cb.extent();
    let mut best = (f32::INFINITY, 0usize, 1usize); // (cost, axis, split)
    for axis in 0..3 {
        if ext[axis] <= 0.0 {
            continue;
        }
        let (lo, scale) = (cb.min[axis], BINS as f32 / ext[axis]);
        let mut bin_b = [Aabb::EMPTY; BINS];
        let mut bin_n = [0usize; BINS];
        for &p in &order[start..end] {
            let k = bin(&bounds[p as usize], axis, lo, scale);
            bin_b[k] = bin_b[k].union(&bounds[p as usize]);
            bin_n[k] += 1;
        }
        // Sweep from the right, then from the left: O(BINS) per axis.
        let mut right_cost = [0.0f32; BINS];
        let (mut rb, mut rn) = (Aabb::EMPTY, 0usize);
        for k in (1..BINS).rev() {
            rb = rb.union(&bin_b[k]);
            rn += bin_n[k];
            right_cost[k] = if rn == 0 {
                f32::INFINITY
            } else {
                rb.surface() * rn as f32
            };
        }
        let (mut lb, mut ln) = (Aabb::EMPTY, 0usize);
        for split in 1..BINS {
            lb = lb.union(&bin_b[split - 1]);
            ln += bin_n[split - 1];
            if ln == 0 || ln == n {
                continue;
            }
            let cost = lb.surface() * ln as f32 + right_cost[split];
            if cost < best.0 {
                best = (cost, axis, split);
            }
        }
    }
    let axis = best.1;
    if !best.0.is_finite() {
        // All centroids coincide: split in the middle of the list.
        return split_at(bounds, order, start, start + n / 2, end, axis, nodes, idx);
    }
    let (lo, scale) = (cb.min[axis], BINS as f32 / ext[axis]);
    let bin_of = |p: u32| bin(&bounds[p as usize], axis, lo, scale);
    // Partition by bin.
    let slice = &mut order[start..end];
    let mut i = 0;
    for j in 0..slice.len() {
        if bin_of(slice[j]) < best.2 {
            slice.swap(i, j);
            i += 1;
        }
    }
    split_at(bounds, order, start, start + i, end, axis, nodes, idx)
}

#[allow(clippy::too_many_arguments)]
fn split_at(
    bounds: &[Aabb],
    order: &mut [u32],
    start: usize,
    mid: usize,
    end: usize,
    axis: usize,
    nodes: &mut Vec<Node>,
    idx: usize,
) -> usize {
    build_node(bounds, order, start, mid, nodes);
    let right = build_node(bounds, order, mid, end, nodes);
    nodes[idx].start_or_right = right as u32;
    nodes[idx].count = 0;
    nodes[idx].axis = axis as u8;
    idx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::V3;
    use rand::{Rng, SeedableRng};

    /// Coplanar faces (a door set flush in its wall, a step against a landing) meet a ray at
    /// exactly the same distance: the solid of lowest index wins, whichever the traversal
    /// reaches first — here the hint (the previous ray's solid) is the other one.
    #[test]
    fn exact_ties_go_to_the_lowest_index() {
        let wall = Shape::Cuboid {
            min: [-3.0, 5.0, 0.0],
            max: [3.0, 5.2, 3.0],
        };
        let door = Shape::Cuboid {
            min: [-0.5, 5.0, 0.0],
            max: [0.5, 5.1, 2.0],
        };
        let ray = Ray::new(V3::new(0.1, 0.0, 1.0), V3::new(0.0, 1.0, 0.02));
        for shapes in [[wall, door], [door, wall]] {
            let bvh = Bvh::build(&shapes);
            for hint in [None, Some(0), Some(1)] {
                let mut scratch = Scratch {
                    hint,
                    ..Scratch::default()
                };
                let (hit, i) = bvh
                    .intersect_with(&shapes, &ray, 1e9, &mut scratch)
                    .expect("the wall is ahead");
                assert_eq!(i, 0, "hint {hint:?}");
                assert_eq!(hit.t, 5.0);
            }
        }
    }

    /// The hierarchy must find exactly what testing every shape finds.
    #[test]
    fn equals_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut shapes = Vec::new();
        for i in 0..300 {
            let c = [
                rng.random_range(-20.0..20.0f32),
                rng.random_range(1.0..60.0f32),
                rng.random_range(0.0..5.0f32),
            ];
            let r = rng.random_range(0.1..1.5f32);
            shapes.push(match i % 3 {
                0 => Shape::Sphere {
                    centre: c,
                    radius: r,
                },
                1 => Shape::Cylinder {
                    centre: [c[0], c[1]],
                    radius: r,
                    z0: 0.0,
                    z1: c[2] + 1.0,
                },
                _ => Shape::Cuboid {
                    min: [c[0] - r, c[1] - r, c[2] - r],
                    max: [c[0] + r, c[1] + 0.5 * r, c[2] + 2.0 * r],
                },
            });
        }
        let bvh = Bvh::build(&shapes);
        assert!(bvh.depth() < 20, "depth {}", bvh.depth());
        let mut hits = 0;
        for _ in 0..5000 {
            let o = V3::new(rng.random_range(-5.0..5.0), 0.0, rng.random_range(0.5..3.0));
            let d = V3::new(
                rng.random_range(-1.0..1.0),
                1.0,
                rng.random_range(-0.5..0.5),
            );
            let ray = Ray::new(o, d);
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ray, 1e9).map(|h| (h.t, i)))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let fast = bvh.intersect(&shapes, &ray, 1e9).map(|(h, i)| (h.t, i));
            assert_eq!(brute, fast);
            hits += brute.is_some() as usize;
        }
        assert!(hits > 1000, "the test must exercise hits: {hits}");
        // Rays lying exactly in a box face's plane, parallel to it (0 · inf = NaN in the
        // slab test): horizontal rays at the height of cuboid tops and bottoms, and rays
        // with no x component at a cuboid's side.
        let mut edge_hits = 0;
        for s in shapes.iter().take(60) {
            let Shape::Cuboid { min, max } = *s else {
                continue;
            };
            for (o, d) in [
                (V3::new(min[0] + 0.1, 0.0, min[2]), V3::new(0.01, 1.0, 0.0)),
                (V3::new(min[0] + 0.1, 0.0, max[2]), V3::new(0.0, 1.0, 0.0)),
                (V3::new(min[0], 0.0, min[2] + 0.1), V3::new(0.0, 1.0, 0.02)),
            ] {
                let ray = Ray::new(o, d);
                let brute = shapes
                    .iter()
                    .enumerate()
                    .filter_map(|(i, s)| s.intersect(&ray, 1e9).map(|h| (h.t, i)))
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                let fast = bvh.intersect(&shapes, &ray, 1e9).map(|(h, i)| (h.t, i));
                assert_eq!(brute, fast, "ray {o:?} {d:?}");
                edge_hits += brute.is_some() as usize;
            }
        }
        assert!(edge_hits > 10, "edge rays must hit something: {edge_hits}");
    }
}
