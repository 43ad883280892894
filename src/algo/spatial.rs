//! Spatial indexing shared by all algorithms: an own f64 kd-tree ([`KdIndex`]) and voxel hashing.
//!
//! Distance semantics follow Open3D (nanoflann): squared distances are `dx²+dy²+dz²` computed in
//! f64 on the raw coordinates, and every radius test is strict (`d² < r²`). Non-finite points
//! (NaN/inf in any coordinate) are never put in the index, so they are never anyone's neighbour.

use rayon::prelude::*;

use super::{AlgoError, Progress};

/// Points per parallel work unit. Large enough to amortise rayon overhead, small enough that
/// a chunk of radius queries stays well under the ~50 ms cancel-check budget.
pub const CHUNK: usize = 2048;

/// True when all three coordinates are finite.
#[inline]
pub fn is_finite3(p: &[f64; 3]) -> bool {
    p[0].is_finite() && p[1].is_finite() && p[2].is_finite()
}

/// Squared Euclidean distance, summed in x, y, z order like nanoflann so results match Open3D bit for bit.
#[inline]
pub fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// One neighbour: the ORIGINAL index of the point in the input slice and its squared distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    pub index: usize,
    pub dist2: f64,
}

/// A neighbour in tree order: the point's slot in [`KdIndex::points`] and its squared distance.
/// Algorithms that run every point's query work in slots, so neighbours are contiguous in memory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlotNeighbor {
    pub slot: u32,
    pub dist2: f64,
}

/// Most points per leaf (leaves hold about LEAF/2 to LEAF). Leaf sizes from 12 to 48 performed
/// alike on the bench scene for 20-NN, radius counts and DBSCAN; much smaller or larger ones were
/// slower (re-measure with `pointd bench` before changing it).
const LEAF: usize = 32;

/// A balanced kd-tree over the finite points of a slice, written for the all-points queries of
/// this crate (kiddo allocates a result `Vec` per query and visits through generics, which
/// dominates such queries).
///
/// The finite points are copied in leaf order (each leaf's points are contiguous, and leaves that
/// are close in space are close in memory), so running every point's query in slot order is
/// cache-friendly. The tree is implicit (heap numbering, every split at the median position), so
/// a node's point range follows from its number; each node stores only its tight bounding box,
/// which prunes much better than split planes on flat scenes. Distances are exact f64 `dist2` on
/// the original coordinates, so every result is what a brute-force scan would give.
pub struct KdIndex {
    /// Finite points in leaf order.
    pts: Vec<[f64; 3]>,
    /// Original index of each slot.
    ids: Vec<u32>,
    /// Bounding box per node, heap-numbered (children of k are 2k+1 and 2k+2): [lo, hi].
    boxes: Vec<[[f64; 3]; 2]>,
    /// Number of internal levels: nodes `>= 2^depth − 1` are leaves.
    depth: u32,
}

/// Lower bound of the squared distance from `q` to any point in box `b`. Rounding is monotone, so
/// it is never above the `dist2` of a point inside the box: pruning on it is exact.
#[inline]
pub fn box_min2(q: &[f64; 3], b: &[[f64; 3]; 2]) -> f64 {
    let mut s = 0.0;
    for a in 0..3 {
        let d = if q[a] < b[0][a] {
            b[0][a] - q[a]
        } else if q[a] > b[1][a] {
            q[a] - b[1][a]
        } else {
            0.0
        };
        s += d * d;
    }
    s
}

/// Upper bound of the squared distance from `q` to any point in box `b` (same monotonicity).
#[inline]
pub fn box_max2(q: &[f64; 3], b: &[[f64; 3]; 2]) -> f64 {
    let mut s = 0.0;
    for a in 0..3 {
        let d = (q[a] - b[0][a]).abs().max((b[1][a] - q[a]).abs());
        s += d * d;
    }
    s
}

fn bbox_of(pts: &[([f64; 3], u32)]) -> [[f64; 3]; 2] {
    let mut b = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
    for (p, _) in pts {
        for a in 0..3 {
            b[0][a] = b[0][a].min(p[a]);
            b[1][a] = b[1][a].max(p[a]);
        }
    }
    b
}

/// Recursively partitions `items` at the median of its widest axis, `levels` times.
fn partition(items: &mut [([f64; 3], u32)], levels: u32) {
    if levels == 0 || items.len() < 2 {
        return;
    }
    let b = bbox_of(items);
    let ext = [b[1][0] - b[0][0], b[1][1] - b[0][1], b[1][2] - b[0][2]];
    let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
        0
    } else if ext[1] >= ext[2] {
        1
    } else {
        2
    };
    let mid = items.len() / 2;
    items.select_nth_unstable_by(mid, |x, y| x.0[axis].total_cmp(&y.0[axis]));
    let (l, r) = items.split_at_mut(mid);
    // Parallel only where a subtree is big enough to pay for the task.
    if l.len() > 1 << 15 {
        rayon::join(|| partition(l, levels - 1), || partition(r, levels - 1));
    } else {
        partition(l, levels - 1);
        partition(r, levels - 1);
    }
}

/// A tree node during traversal: its heap number, its slot range and its depth.
#[derive(Debug, Clone, Copy)]
struct At {
    node: usize,
    lo: usize,
    hi: usize,
    level: u32,
}

impl At {
    fn root(n: usize) -> At {
        At {
            node: 0,
            lo: 0,
            hi: n,
            level: 0,
        }
    }

    /// The two children: the build split every range at its middle.
    #[inline]
    fn children(self) -> [At; 2] {
        let mid = self.lo + (self.hi - self.lo) / 2;
        let level = self.level + 1;
        [
            At {
                node: 2 * self.node + 1,
                lo: self.lo,
                hi: mid,
                level,
            },
            At {
                node: 2 * self.node + 2,
                lo: mid,
                hi: self.hi,
                level,
            },
        ]
    }
}

/// kNN scratch state: the best `k` so far, ascending, admitted only below `bound`.
struct Knn<'a> {
    out: &'a mut Vec<SlotNeighbor>,
    k: usize,
    /// A point (or box) is admitted iff its squared distance is `< worst`, or always while `fill`.
    worst: f64,
    /// Without a radius, everything is admitted until there are `k` (even an overflowed `inf`).
    fill: bool,
}

impl Knn<'_> {
    #[inline]
    fn admits(&self, d: f64) -> bool {
        d < self.worst || self.fill
    }

    /// Inserts an admitted point, keeping `out` ascending and at most `k` long.
    #[inline]
    fn push(&mut self, slot: u32, d: f64) {
        let item = SlotNeighbor { slot, dist2: d };
        let mut i = self.out.len();
        if i == self.k {
            i -= 1;
            self.out[i] = item;
        } else {
            self.out.push(item);
        }
        while i > 0 && self.out[i - 1].dist2 > d {
            self.out.swap(i - 1, i);
            i -= 1;
        }
        if self.out.len() == self.k {
            self.fill = false;
            self.worst = self.out[self.k - 1].dist2;
        }
    }
}

impl KdIndex {
    /// Builds the index over the finite points of `positions`.
    /// Fails only if there are more than `u32::MAX` points.
    pub fn new(positions: &[[f64; 3]]) -> Result<KdIndex, AlgoError> {
        if positions.len() >= u32::MAX as usize {
            return Err(AlgoError::InvalidInput(format!(
                "too many points for the kd-tree: {}",
                positions.len()
            )));
        }
        let mut items: Vec<([f64; 3], u32)> = (0..positions.len())
            .filter(|&i| is_finite3(&positions[i]))
            .map(|i| (positions[i], i as u32))
            .collect();
        // Enough levels that every leaf holds at most LEAF points.
        let mut depth = 0u32;
        while (items.len() >> depth) > LEAF {
            depth += 1;
        }
        // The splits go on below the leaves until single points, without nodes: the leaves are
        // those of `depth` levels, and inside each leaf consecutive slots are near each other,
        // which keeps the warm start of `par_knn_slots` tight.
        partition(&mut items, depth + LEAF.ilog2() + 1);
        let n_nodes = (1usize << (depth + 1)) - 1;
        let first_leaf = (1usize << depth) - 1;
        let mut boxes = vec![[[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]]; n_nodes];
        boxes[first_leaf..]
            .par_iter_mut()
            .enumerate()
            .for_each(|(l, b)| {
                let (lo, hi) = leaf_range(items.len(), depth, l);
                *b = bbox_of(&items[lo..hi]);
            });
        for k in (0..first_leaf).rev() {
            let (l, r) = (boxes[2 * k + 1], boxes[2 * k + 2]);
            boxes[k] = [
                [
                    l[0][0].min(r[0][0]),
                    l[0][1].min(r[0][1]),
                    l[0][2].min(r[0][2]),
                ],
                [
                    l[1][0].max(r[1][0]),
                    l[1][1].max(r[1][1]),
                    l[1][2].max(r[1][2]),
                ],
            ];
        }
        // The positions take the items' own allocation (an in-place collect), so the build never
        // holds the items and a second copy of the points at once.
        let ids = items.iter().map(|x| x.1).collect();
        let mut pts: Vec<[f64; 3]> = items.into_iter().map(|x| x.0).collect();
        pts.shrink_to_fit();
        Ok(KdIndex {
            pts,
            ids,
            boxes,
            depth,
        })
    }

    /// Number of indexed (finite) points.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// The indexed points in slot (leaf) order.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.pts
    }

    /// The original index of each slot.
    pub fn slot_ids(&self) -> &[u32] {
        &self.ids
    }

    /// kNN in slots: the `k` nearest with `d² < bound2` (`None`: no bound), ascending, into `out`.
    pub fn knn_slots(
        &self,
        q: &[f64; 3],
        k: usize,
        bound2: Option<f64>,
        out: &mut Vec<SlotNeighbor>,
    ) {
        out.clear();
        if k == 0 || self.pts.is_empty() || bound2.is_some_and(|b| b.is_nan() || b <= 0.0) {
            return;
        }
        let mut st = Knn {
            out,
            k,
            worst: bound2.unwrap_or(f64::INFINITY),
            fill: bound2.is_none(),
        };
        self.knn_node(At::root(self.pts.len()), q, &mut st);
    }

    fn knn_node(&self, at: At, q: &[f64; 3], st: &mut Knn) {
        if at.level == self.depth {
            for s in at.lo..at.hi {
                let d = dist2(q, &self.pts[s]);
                if st.admits(d) {
                    st.push(s as u32, d);
                }
            }
            return;
        }
        let [(a, da), (b, db)] = self.children_nearer_first(at, q);
        if st.admits(da) {
            self.knn_node(a, q, st);
        }
        if st.admits(db) {
            self.knn_node(b, q, st);
        }
    }

    /// The two children of internal node `at` with their box distance² to `q`, the nearer first:
    /// descending it first tightens kNN bounds and reaches count caps sooner.
    #[inline]
    fn children_nearer_first(&self, at: At, q: &[f64; 3]) -> [(At, f64); 2] {
        let [l, r] = at.children();
        let (dl, dr) = (
            box_min2(q, &self.boxes[l.node]),
            box_min2(q, &self.boxes[r.node]),
        );
        if dl <= dr {
            [(l, dl), (r, dr)]
        } else {
            [(r, dr), (l, dl)]
        }
    }

    /// Calls `f(slot, d²)` for every indexed point with `d² < r2`, in no particular order.
    #[inline]
    pub fn radius_visit_slots(&self, q: &[f64; 3], r2: f64, mut f: impl FnMut(u32, f64)) {
        if self.pts.is_empty() || r2.is_nan() || r2 <= 0.0 {
            return;
        }
        self.within_node::<true>(At::root(self.pts.len()), q, r2, usize::MAX, &mut f);
    }

    /// Calls `f(slot)` for every indexed point with `d² < r2` and `slot < below`, in no particular
    /// order. Boxes entirely inside the ball are taken whole, without a distance per point, and
    /// subtrees whose slots are all `>= below` are skipped (DBSCAN unites each pair once).
    #[inline]
    pub fn slots_within(&self, q: &[f64; 3], r2: f64, below: usize, mut f: impl FnMut(u32)) {
        if self.pts.is_empty() || r2.is_nan() || r2 <= 0.0 {
            return;
        }
        self.within_node::<false>(At::root(self.pts.len()), q, r2, below, &mut |s, _| f(s));
    }

    /// The radius traversal. Without `DIST` the callback's distance is meaningless (NaN), which
    /// lets boxes inside the ball skip the per-point distances.
    fn within_node<const DIST: bool>(
        &self,
        at: At,
        q: &[f64; 3],
        r2: f64,
        below: usize,
        f: &mut impl FnMut(u32, f64),
    ) {
        if at.lo >= below {
            return;
        }
        let b = &self.boxes[at.node];
        if box_min2(q, b) >= r2 {
            return;
        }
        let hi = at.hi.min(below);
        if !DIST && box_max2(q, b) < r2 {
            for s in at.lo..hi {
                f(s as u32, f64::NAN);
            }
            return;
        }
        if at.level == self.depth {
            for s in at.lo..hi {
                let d = dist2(q, &self.pts[s]);
                if d < r2 {
                    f(s as u32, d);
                }
            }
            return;
        }
        for c in at.children() {
            self.within_node::<DIST>(c, q, r2, below, f);
        }
    }

    /// Number of indexed points with `d² < r2`, counting stops once it reaches `cap`.
    /// Boxes entirely inside the ball are counted without looking at their points, and the nearer
    /// child is counted first so the cap is reached early.
    #[inline]
    pub fn radius_count_capped(&self, q: &[f64; 3], r2: f64, cap: usize) -> usize {
        if self.pts.is_empty() || r2.is_nan() || r2 <= 0.0 || cap == 0 {
            return 0;
        }
        if box_min2(q, &self.boxes[0]) >= r2 {
            return 0;
        }
        let mut n = 0;
        self.count_node(At::root(self.pts.len()), q, r2, cap, &mut n);
        n.min(cap)
    }

    /// Counts node `at` (already known to intersect the ball) into `n`.
    fn count_node(&self, at: At, q: &[f64; 3], r2: f64, cap: usize, n: &mut usize) {
        if box_max2(q, &self.boxes[at.node]) < r2 {
            *n += at.hi - at.lo;
            return;
        }
        if at.level == self.depth {
            for s in at.lo..at.hi {
                if dist2(q, &self.pts[s]) < r2 {
                    *n += 1;
                }
            }
            return;
        }
        let [(a, da), (b, db)] = self.children_nearer_first(at, q);
        if da < r2 {
            self.count_node(a, q, r2, cap, n);
        }
        if db < r2 && *n < cap {
            self.count_node(b, q, r2, cap, n);
        }
    }

    /// Runs `f(slot, point)` for every indexed point in parallel chunks of [`CHUNK`] slots, in slot
    /// order (neighbouring queries touch the same tree nodes), and returns the results by ORIGINAL
    /// index, with `missing` for the non-finite points. Checks `progress` once per chunk.
    pub fn par_map_slots<T, F>(
        &self,
        n: usize,
        missing: T,
        progress: &dyn Progress,
        stage: &str,
        f: F,
    ) -> Result<Vec<T>, AlgoError>
    where
        T: Send + Sync + Clone,
        F: Fn(usize, &[f64; 3]) -> T + Sync,
    {
        let by_slot = par_map_indexed(self.pts.len(), progress, stage, |s| f(s, &self.pts[s]))?;
        Ok(to_original(by_slot, &self.ids, n, missing))
    }

    /// The `k` nearest indexed points to `q` (the query point itself included if indexed),
    /// ascending by distance, written into `out` (cleared first).
    pub fn knn(&self, q: &[f64; 3], k: usize, out: &mut Vec<Neighbor>) {
        SLOTS.with(|b| {
            let mut buf = b.borrow_mut();
            self.knn_slots(q, k, None, &mut buf);
            self.to_neighbors(&buf, out);
        });
    }

    /// Open3D's hybrid search: the `k` nearest, truncated to those with `d < radius`, ascending.
    /// Searching for the `k` nearest among the points with `d² < r²` is the same set, and prunes
    /// far more.
    pub fn hybrid(&self, q: &[f64; 3], k: usize, radius: f64, out: &mut Vec<Neighbor>) {
        SLOTS.with(|b| {
            let mut buf = b.borrow_mut();
            self.knn_slots(q, k, Some(radius * radius), &mut buf);
            self.to_neighbors(&buf, out);
        });
    }

    fn to_neighbors(&self, slots: &[SlotNeighbor], out: &mut Vec<Neighbor>) {
        out.clear();
        out.extend(slots.iter().map(|s| Neighbor {
            index: self.ids[s.slot as usize] as usize,
            dist2: s.dist2,
        }));
    }

    /// Calls `f(original_index, d²)` for every indexed point with `d < radius`, in no particular order.
    #[inline]
    pub fn radius_visit(&self, q: &[f64; 3], radius: f64, mut f: impl FnMut(usize, f64)) {
        if radius.is_nan() || radius <= 0.0 {
            return;
        }
        self.radius_visit_slots(q, radius * radius, |s, d| {
            f(self.ids[s as usize] as usize, d)
        });
    }

    /// Number of indexed points with `d < radius` (the query point itself counts if indexed).
    #[inline]
    pub fn radius_count(&self, q: &[f64; 3], radius: f64) -> usize {
        if radius.is_nan() || radius <= 0.0 {
            return 0;
        }
        self.radius_count_capped(q, radius * radius, usize::MAX)
    }

    /// All indexed points with `d < radius`, ascending by distance then index, into `out`.
    pub fn radius(&self, q: &[f64; 3], radius: f64, out: &mut Vec<Neighbor>) {
        out.clear();
        self.radius_visit(q, radius, |index, dist2| {
            out.push(Neighbor { index, dist2 })
        });
        out.sort_unstable_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)));
    }

    /// The nearest indexed point to `q`, if any.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<Neighbor> {
        SLOTS.with(|b| {
            let mut buf = b.borrow_mut();
            self.knn_slots(q, 1, None, &mut buf);
            buf.first().map(|s| Neighbor {
                index: self.ids[s.slot as usize] as usize,
                dist2: s.dist2,
            })
        })
    }

    /// The nearest point, the lowest index among equally near ones: unlike [`KdIndex::nearest`],
    /// which follows the tree's slot order on ties, the same answer from any index over a subset
    /// (in input order) that holds every point within that distance.
    pub fn nearest_lowest(&self, q: &[f64; 3]) -> Option<Neighbor> {
        let best = self.nearest(q)?;
        // Every point at d² <= best (the bound is strict): usually the one.
        let bound = Some(best.dist2.next_up());
        let mut k = 2;
        SLOTS.with(|b| {
            let mut buf = b.borrow_mut();
            loop {
                self.knn_slots(q, k, bound, &mut buf);
                if buf.len() < k {
                    break;
                }
                k *= 4;
            }
            buf.iter()
                .map(|s| Neighbor {
                    index: self.ids[s.slot as usize] as usize,
                    dist2: s.dist2,
                })
                .min_by_key(|n| n.index)
        })
    }
}

/// A leaf within reach of a batch of queries: its slot range and tight bounding box.
#[derive(Debug, Clone, Copy)]
pub struct LeafNear {
    /// Leaf number, 0-based in slot order (see [`KdIndex::leaf_slots`]).
    pub id: usize,
    pub lo: usize,
    pub hi: usize,
    pub bbox: [[f64; 3]; 2],
}

impl LeafNear {
    /// Lower bound of `dist2(q, p)` over this leaf's points (exact for pruning, see [`box_min2`]).
    #[inline]
    pub fn min2(&self, q: &[f64; 3]) -> f64 {
        box_min2(q, &self.bbox)
    }

    /// Upper bound of `dist2(q, p)` over this leaf's points.
    #[inline]
    pub fn max2(&self, q: &[f64; 3]) -> f64 {
        box_max2(q, &self.bbox)
    }
}

/// Lower bound of `dist2(p, q)` for any `p` in box `a` and `q` in box `b`. Per axis the gap
/// `lo_b − hi_a` is at most `q − p` and rounding is monotone, so the computed bound is never above
/// a computed point distance: a leaf beyond reach of a leaf's box is beyond reach of its points.
#[inline]
pub fn box_box_min2(a: &[[f64; 3]; 2], b: &[[f64; 3]; 2]) -> f64 {
    let mut s = 0.0;
    for k in 0..3 {
        let d = if b[0][k] > a[1][k] {
            b[0][k] - a[1][k]
        } else if a[0][k] > b[1][k] {
            a[0][k] - b[1][k]
        } else {
            0.0
        };
        s += d * d;
    }
    s
}

/// Leaves per parallel work unit of [`KdIndex::par_map_leaves`] (about [`CHUNK`] points).
const LEAF_BATCH: usize = CHUNK / LEAF * 2;

impl KdIndex {
    /// Leaves whose box is closer than `reach2` to box `b`, nearest first, into `out`.
    fn leaves_near(&self, b: &[[f64; 3]; 2], reach2: f64, out: &mut Vec<(f64, LeafNear)>) {
        out.clear();
        self.leaves_near_node(At::root(self.pts.len()), b, reach2, out);
        out.sort_unstable_by(|x, y| x.0.total_cmp(&y.0));
    }

    fn leaves_near_node(
        &self,
        at: At,
        b: &[[f64; 3]; 2],
        reach2: f64,
        out: &mut Vec<(f64, LeafNear)>,
    ) {
        if at.lo >= at.hi {
            return;
        }
        let bb = &self.boxes[at.node];
        let d = box_box_min2(bb, b);
        // NaN (an empty box or reach) is never within reach.
        if d.partial_cmp(&reach2) != Some(std::cmp::Ordering::Less) {
            return;
        }
        if at.level == self.depth {
            out.push((
                d,
                LeafNear {
                    id: at.node + 1 - (1usize << self.depth),
                    lo: at.lo,
                    hi: at.hi,
                    bbox: *bb,
                },
            ));
            return;
        }
        for c in at.children() {
            self.leaves_near_node(c, b, reach2, out);
        }
    }

    /// Runs every indexed point's query one leaf at a time: for each leaf the leaves within
    /// `reach2(leaf box)` of its box are found once, nearest first, and `f(leaf, near, out)` must
    /// push exactly one result per slot of `leaf`, in slot order.
    /// Any point closer than the reach to one of the leaf's points is in `near`, so a query of
    /// radius² ≤ reach2 that scans `near` sees exactly what a whole-tree query sees, without
    /// descending the tree per point. Results come back by slot; parallel over batches of leaves,
    /// checking `progress` once per batch.
    pub fn par_map_leaves<T, R, F>(
        &self,
        progress: &dyn Progress,
        stage: &str,
        reach2: R,
        f: F,
    ) -> Result<Vec<T>, AlgoError>
    where
        T: Send,
        R: Fn(&[[f64; 3]; 2]) -> f64 + Sync,
        F: Fn(&LeafNear, &[LeafNear], &mut Vec<T>) + Sync,
    {
        let m = self.pts.len();
        if m == 0 {
            return Ok(Vec::new());
        }
        let leaves = 1usize << self.depth;
        let first_leaf = leaves - 1;
        let done = Done::new(m, stage, progress);
        let mut out = Vec::with_capacity(m);
        in_waves(leaves.div_ceil(LEAF_BATCH), &mut out, |c| {
            progress.check()?;
            let mut out = Vec::new();
            let mut near = Vec::new();
            let mut cands: Vec<LeafNear> = Vec::new();
            let mut count = 0;
            for l in c * LEAF_BATCH..((c + 1) * LEAF_BATCH).min(leaves) {
                let (lo, hi) = leaf_range(m, self.depth, l);
                if lo >= hi {
                    continue;
                }
                let bbox = self.boxes[first_leaf + l];
                self.leaves_near(&bbox, reach2(&bbox), &mut near);
                // The leaf itself first: it holds the nearest points of most of its queries,
                // which tightens kNN bounds and reaches count caps soonest.
                cands.clear();
                cands.extend(near.iter().map(|x| x.1).filter(|c| c.lo == lo));
                cands.extend(near.iter().map(|x| x.1).filter(|c| c.lo != lo));
                f(
                    &LeafNear {
                        id: l,
                        lo,
                        hi,
                        bbox,
                    },
                    &cands,
                    &mut out,
                );
                count += hi - lo;
            }
            done.add(count);
            Ok(out)
        })?;
        if out.len() != m {
            return Err(AlgoError::InvalidInput(format!(
                "internal: {} leaf results for {m} points",
                out.len()
            )));
        }
        Ok(out)
    }

    /// The slot range of every leaf, by leaf number (empty ranges only in an empty index).
    pub fn leaf_slots(&self) -> Vec<(usize, usize)> {
        if self.pts.is_empty() {
            return Vec::new();
        }
        (0..1usize << self.depth)
            .map(|l| leaf_range(self.pts.len(), self.depth, l))
            .collect()
    }

    /// Reorders per-slot results into ORIGINAL index order, with `missing` for non-finite points.
    pub fn slots_to_original<T: Clone>(&self, by_slot: Vec<T>, n: usize, missing: T) -> Vec<T> {
        to_original(by_slot, &self.ids, n, missing)
    }

    /// kNN of `q` among the points of `near` with `d² < bound2`, ascending, into `out`: the same
    /// distances as [`KdIndex::knn_slots`] with that bound whenever `near` holds every leaf that
    /// can have a point closer than `bound2` (ties at the k-th distance may pick other points).
    #[inline]
    pub fn knn_among(
        &self,
        q: &[f64; 3],
        k: usize,
        bound2: f64,
        near: &[LeafNear],
        out: &mut Vec<SlotNeighbor>,
    ) {
        self.knn_among_bounded(q, k, bound2, false, near, out)
    }

    /// [`KdIndex::knn_among`]; `tight` says that `bound2` is already close to the k-th distance
    /// (a warm start), so the candidates are not cut back as soon as k are in.
    fn knn_among_bounded(
        &self,
        q: &[f64; 3],
        k: usize,
        bound2: f64,
        tight: bool,
        near: &[LeafNear],
        out: &mut Vec<SlotNeighbor>,
    ) {
        out.clear();
        if k == 0 || bound2.is_nan() || bound2 <= 0.0 {
            return;
        }
        // dist2 of finite points is never NaN, so the plain comparison is a total order.
        let by_dist = |a: &SlotNeighbor, b: &SlotNeighbor| {
            a.dist2
                .partial_cmp(&b.dist2)
                .unwrap_or(std::cmp::Ordering::Equal)
        };
        // Candidates are appended unordered; once k are in (without a tight bound), and whenever
        // 3k have piled up, they are cut back to the k nearest by a linear-time selection, which
        // tightens `worst`. Keeping `out` sorted on every admission spent ~45 % of a 20-NN run
        // shifting elements; cutting back after every leaf spent ~35 % in selections.
        let mut worst = bound2;
        let mut cut = tight;
        for leaf in near {
            if leaf.min2(q) >= worst {
                continue;
            }
            for s in leaf.lo..leaf.hi {
                let d = dist2(q, &self.pts[s]);
                if d < worst {
                    out.push(SlotNeighbor {
                        slot: s as u32,
                        dist2: d,
                    });
                }
            }
            if (!cut && out.len() >= k) || out.len() > 3 * k {
                cut = true;
                out.select_nth_unstable_by(k - 1, by_dist);
                out.truncate(k);
                worst = out[k - 1].dist2;
            }
        }
        if out.len() > 2 * k {
            out.select_nth_unstable_by(k - 1, by_dist);
            out.truncate(k);
        }
        out.sort_unstable_by(|a, b| by_dist(a, b).then(a.slot.cmp(&b.slot)));
        out.truncate(k);
    }

    /// Every indexed point's kNN (bounded by `d² < bound2` when given, as [`KdIndex::knn_slots`]),
    /// passed to `f(slot, neighbours)`; results by slot. Runs a leaf at a time: with a bound the
    /// leaves within it are scanned; without one, the leaves within the leaf's own diagonal, and
    /// the result stands only if k points were found closer than that reach (so no point outside
    /// the scanned leaves can be closer); otherwise the query is redone over the whole tree.
    /// The distances are always exactly the whole-tree ones.
    pub fn par_knn_slots<T, F>(
        &self,
        k: usize,
        bound2: Option<f64>,
        progress: &dyn Progress,
        stage: &str,
        f: F,
    ) -> Result<Vec<T>, AlgoError>
    where
        T: Send,
        F: Fn(usize, &[SlotNeighbor]) -> T + Sync,
    {
        let reach = |b: &[[f64; 3]; 2]| match bound2 {
            Some(r2) => r2,
            // Half the squared diagonal: usually enough for k ≈ leaf size, and a smaller
            // reach scans fewer leaves; the rare miss is redone over the tree.
            None => 0.5 * box_max2(&b[0], b),
        };
        self.par_map_leaves(progress, stage, reach, |leaf, near, out| {
            let mut nb = Vec::with_capacity(k.min(1 << 12));
            let reach2 = reach(&leaf.bbox);
            // The previous query's position and k-th distance: its k neighbours are within
            // r + |q − prev| of q (triangle inequality), so k points lie inside that ball, and
            // a scan bounded by it is exact whenever it finds k. Consecutive slots are close,
            // so the warm bound starts near the answer instead of at the leaf's reach.
            let mut prev: Option<([f64; 3], f64)> = None;
            for s in leaf.lo..leaf.hi {
                let q = &self.pts[s];
                let warm = prev.map(|(p, r2)| {
                    // Inflated past rounding, and positive so exact duplicates (r = 0) are found.
                    let w = (r2.sqrt() + dist2(q, &p).sqrt()) * (1.0 + 1e-9);
                    (w * w).max(f64::MIN_POSITIVE)
                });
                match warm {
                    Some(w) if w < reach2 => {
                        self.knn_among_bounded(q, k, w, true, near, &mut nb);
                        if nb.len() < k {
                            self.knn_among(q, k, reach2, near, &mut nb);
                        }
                    }
                    _ => self.knn_among(q, k, reach2, near, &mut nb),
                }
                if nb.len() < k && bound2.is_none() {
                    self.knn_slots(q, k, None, &mut nb);
                }
                prev = (nb.len() == k).then(|| (*q, nb[k - 1].dist2));
                out.push(f(s, &nb));
            }
        })
    }

    /// Number of points of `near` with `d² < r2`, stopping once it reaches `cap`; the same as
    /// [`KdIndex::radius_count_capped`] when `near` holds every leaf within `r2` of `q`.
    #[inline]
    pub fn count_among(&self, q: &[f64; 3], r2: f64, cap: usize, near: &[LeafNear]) -> usize {
        let mut n = 0;
        for leaf in near {
            if n >= cap {
                break;
            }
            if leaf.min2(q) >= r2 {
                continue;
            }
            if leaf.max2(q) < r2 {
                n += leaf.hi - leaf.lo;
                continue;
            }
            for s in leaf.lo..leaf.hi {
                if dist2(q, &self.pts[s]) < r2 {
                    n += 1;
                }
            }
        }
        n.min(cap)
    }

    /// Calls `f(slot)` for every point of `near` with `d² < r2` and `slot < below` (each leaf
    /// wholly inside the ball without per-point distances), like [`KdIndex::slots_within`].
    #[inline]
    pub fn slots_within_among(
        &self,
        q: &[f64; 3],
        r2: f64,
        below: usize,
        near: &[LeafNear],
        mut f: impl FnMut(u32),
    ) {
        for leaf in near {
            if leaf.lo >= below || leaf.min2(q) >= r2 {
                continue;
            }
            let hi = leaf.hi.min(below);
            if leaf.max2(q) < r2 {
                for s in leaf.lo..hi {
                    f(s as u32);
                }
                continue;
            }
            for s in leaf.lo..hi {
                if dist2(q, &self.pts[s]) < r2 {
                    f(s as u32);
                }
            }
        }
    }
}

thread_local! {
    /// Per-thread kNN scratch for the index-returning wrappers: no allocation per query.
    static SLOTS: std::cell::RefCell<Vec<SlotNeighbor>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Point range `[lo, hi)` of leaf number `l` (0-based among the leaves) of a tree over `n` points
/// with `depth` levels: the same median halving as the build.
fn leaf_range(n: usize, depth: u32, l: usize) -> (usize, usize) {
    let (mut lo, mut hi) = (0, n);
    for level in (0..depth).rev() {
        let mid = lo + (hi - lo) / 2;
        if (l >> level) & 1 == 0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    (lo, hi)
}

/// Runs `f(i)` for every `i` in `0..n` in parallel chunks of [`CHUNK`], collecting the results in
/// order. Checks `progress` once per chunk and reports the fraction done under `stage`.
pub fn par_map_indexed<T: Send, F: Fn(usize) -> T + Sync>(
    n: usize,
    progress: &dyn Progress,
    stage: &str,
    f: F,
) -> Result<Vec<T>, AlgoError> {
    let done = Done::new(n, stage, progress);
    let mut out = Vec::with_capacity(n);
    in_waves(n.div_ceil(CHUNK), &mut out, |c| {
        progress.check()?;
        let lo = c * CHUNK;
        let hi = (lo + CHUNK).min(n);
        let v: Vec<T> = (lo..hi).map(&f).collect();
        done.add(hi - lo);
        Ok(v)
    })?;
    Ok(out)
}

/// Work done so far across parallel chunks, reported as a fraction of `total` under `stage`.
struct Done<'a> {
    count: std::sync::atomic::AtomicUsize,
    total: usize,
    stage: &'a str,
    progress: &'a dyn Progress,
}

impl<'a> Done<'a> {
    fn new(total: usize, stage: &'a str, progress: &'a dyn Progress) -> Self {
        Done {
            count: std::sync::atomic::AtomicUsize::new(0),
            total,
            stage,
            progress,
        }
    }

    fn add(&self, n: usize) {
        let d = self
            .count
            .fetch_add(n, std::sync::atomic::Ordering::Relaxed)
            + n;
        self.progress
            .report(d as f64 / self.total as f64, self.stage);
    }
}

/// Work units per wave of [`in_waves`]: enough to keep every thread busy between the waves'
/// joins, few enough that a wave's results are a small fraction of the whole.
const WAVE: usize = 256;

/// Runs `f(unit)` for `0..units` in parallel and appends the results to `out` in unit order, a
/// wave of [`WAVE`] units at a time, so that only one wave's results exist besides `out` (joining
/// all the units' vectors at the end would hold every result twice).
pub fn in_waves<T: Send>(
    units: usize,
    out: &mut Vec<T>,
    f: impl Fn(usize) -> Result<Vec<T>, AlgoError> + Sync,
) -> Result<(), AlgoError> {
    for w in (0..units).step_by(WAVE) {
        let parts: Vec<Vec<T>> = (w..(w + WAVE).min(units))
            .into_par_iter()
            .map(&f)
            .collect::<Result<_, AlgoError>>()?;
        for p in parts {
            out.extend(p);
        }
    }
    Ok(())
}

/// Per-slot results (slot `s` belongs to original index `ids[s]`) in ORIGINAL index order, `n`
/// long, with `missing` at the indices no slot names. Permutes in place (following the cycles
/// by swaps) rather than into a second vector, so the results are held once.
pub fn to_original<T: Clone>(mut v: Vec<T>, ids: &[u32], n: usize, missing: T) -> Vec<T> {
    let m = v.len();
    debug_assert_eq!(m, ids.len());
    let mut named = vec![0u64; n.div_ceil(64)];
    for &i in ids {
        named[i as usize / 64] |= 1 << (i % 64);
    }
    // Slots m.. hold `missing` and go to the unnamed indices, ascending.
    let unnamed: Vec<u32> = (0..n as u32)
        .filter(|&i| named[i as usize / 64] & (1 << (i % 64)) == 0)
        .collect();
    v.resize(n, missing);
    let dest = |s: usize| {
        if s < m {
            ids[s] as usize
        } else {
            unnamed[s - m] as usize
        }
    };
    let mut placed = named;
    placed.fill(0);
    for start in 0..n {
        if placed[start / 64] & (1 << (start % 64)) != 0 {
            continue;
        }
        // v[start] holds the value of slot `s`; send it home and take in the one it displaces.
        let mut s = start;
        loop {
            let t = dest(s);
            placed[t / 64] |= 1 << (t % 64);
            if t == start {
                break;
            }
            v.swap(start, t);
            s = t;
        }
    }
    v
}

/// Voxel grid geometry: Open3D's `origin = min_bound − voxel/2` and `key = floor((p − origin) / voxel)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    pub origin: [f64; 3],
    pub size: f64,
}

impl VoxelGrid {
    /// The grid Open3D's `voxel_down_sample` uses for these points (min over finite points).
    /// `Ok(None)` if there is no finite point. Errors on a bad size, or a grid too fine for i32 keys
    /// (Open3D's "voxel_size is too small" check).
    pub fn open3d(positions: &[[f64; 3]], size: f64) -> Result<Option<VoxelGrid>, AlgoError> {
        if !(size.is_finite() && size > 0.0) {
            return Err(AlgoError::InvalidInput(format!(
                "voxelSize must be > 0, got {size}"
            )));
        }
        let Some((lo, hi)) = finite_bounds(positions) else {
            return Ok(None);
        };
        let half = size * 0.5;
        let origin = [lo[0] - half, lo[1] - half, lo[2] - half];
        let extent = (0..3)
            .map(|a| (hi[a] + half) - origin[a])
            .fold(0.0, f64::max);
        if size * (i32::MAX as f64) < extent {
            return Err(AlgoError::InvalidInput(format!(
                "voxelSize {size} is too small for a cloud of extent {extent}"
            )));
        }
        Ok(Some(VoxelGrid { origin, size }))
    }

    /// Voxel key of a (finite) point. Divides rather than multiplying by the inverse, as Open3D does,
    /// so points on voxel boundaries land in the same voxel.
    #[inline]
    pub fn key(&self, p: &[f64; 3]) -> [i64; 3] {
        [
            ((p[0] - self.origin[0]) / self.size).floor() as i64,
            ((p[1] - self.origin[1]) / self.size).floor() as i64,
            ((p[2] - self.origin[2]) / self.size).floor() as i64,
        ]
    }

    /// The corner of voxel `key` with the smallest coordinates.
    #[inline]
    pub fn corner(&self, key: &[i64; 3]) -> [f64; 3] {
        [
            self.origin[0] + key[0] as f64 * self.size,
            self.origin[1] + key[1] as f64 * self.size,
            self.origin[2] + key[2] as f64 * self.size,
        ]
    }
}

/// Packs a non-negative voxel key (each component < 2^32) and a point index into one sortable u128,
/// ordered by key (x, y, z lexicographic) then index.
#[inline]
pub fn pack_key(key: &[i64; 3], index: u32) -> u128 {
    ((key[0] as u32 as u128) << 96)
        | ((key[1] as u32 as u128) << 64)
        | ((key[2] as u32 as u128) << 32)
        | index as u128
}

/// Inverse of [`pack_key`].
#[inline]
pub fn unpack_key(packed: u128) -> ([i64; 3], u32) {
    (
        [
            (packed >> 96) as u32 as i64,
            (packed >> 64) as u32 as i64,
            (packed >> 32) as u32 as i64,
        ],
        packed as u32,
    )
}

/// Min and max corners over the finite points, or `None` if there are none.
pub fn finite_bounds(positions: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    positions
        .par_iter()
        .filter(|p| is_finite3(p))
        .fold(
            || None,
            |acc: Option<([f64; 3], [f64; 3])>, p| {
                Some(match acc {
                    None => (*p, *p),
                    Some((lo, hi)) => (
                        [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                        [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
                    ),
                })
            },
        )
        .reduce(
            || None,
            |a, b| match (a, b) {
                (None, x) | (x, None) => x,
                (Some((l1, h1)), Some((l2, h2))) => Some((
                    [l1[0].min(l2[0]), l1[1].min(l2[1]), l1[2].min(l2[2])],
                    [h1[0].max(h2[0]), h1[1].max(h2[1]), h1[2].max(h2[2])],
                )),
            },
        )
}

/// SplitMix64: a tiny, portable, seedable generator. Used instead of `rand`'s `SmallRng`, whose
/// stream is documented as not portable across versions, so a seed gives the same answer forever.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0), by Lemire's multiply-shift (bias < n/2^64, irrelevant here).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}
