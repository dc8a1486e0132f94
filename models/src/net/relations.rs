//! Rig conditioning: rest positions, node features and the pairwise relations that the graph
//! attention consumes (AnyTop / GRPE: hop distance and edge type; optionally a bucket of the
//! pair's rest-pose distance, [`RelationKinds::spatial_buckets`], of its signed height
//! difference, [`RelationKinds::height`], of its sides of the mid-plane,
//! [`RelationKinds::lateral`], and of its signed front-to-back difference,
//! [`RelationKinds::forward`]).

use candle_core::{Device, Tensor};

use super::NetError;
use super::config::{MAX_NODES, RootLinks};

/// The topological relation of an ordered node pair (i, j), seen from i.
///
/// Precedence, first match wins:
/// 1. [`EdgeType::SelfLoop`]: i = j.
/// 2. [`EdgeType::Parent`]: j is i's parent.
/// 3. [`EdgeType::Child`]: j is one of i's children.
/// 4. [`EdgeType::Sibling`]: i and j share a parent.
/// 5. [`EdgeType::EndEffector`]: j is a leaf (has no children) and none of the above holds.
///    This is AnyTop's end-effector relation: every node gets to single out the extremities.
/// 6. [`EdgeType::None`]: anything else.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum EdgeType {
    /// The pair (i, i).
    SelfLoop = 0,
    /// j is the parent of i.
    Parent = 1,
    /// j is a child of i.
    Child = 2,
    /// i and j have the same parent.
    Sibling = 3,
    /// No closer relation.
    None = 4,
    /// j is a leaf not otherwise related to i.
    EndEffector = 5,
}

impl EdgeType {
    /// Number of edge types.
    pub const COUNT: usize = 6;
}

/// Upper edge of the first rest-distance bucket, in normalised units (bbox diagonal 1); each
/// further edge doubles it ([`spatial_bucket`]).
pub const SPATIAL_FIRST_EDGE: f32 = 0.02;

/// Most rest-distance buckets a model may ask for: 16 doubling edges from 0.02 pass any
/// distance inside a unit-diagonal box many times over.
pub const MAX_SPATIAL_BUCKETS: usize = 16;

/// The rest-distance bucket of a node pair `distance` apart, out of `buckets`: the number of
/// edges `SPATIAL_FIRST_EDGE·2^k` (k = 0..buckets−1) at or below it, so 0 is "within 0.02"
/// and `buckets − 1` is everything past the last edge.
pub fn spatial_bucket(distance: f32, buckets: usize) -> usize {
    let mut edge = SPATIAL_FIRST_EDGE;
    let mut bucket = 0;
    while bucket + 1 < buckets && distance >= edge {
        bucket += 1;
        edge *= 2.0;
    }
    bucket
}

/// Number of signed rest-height classes ([`height_class`]).
pub const HEIGHT_CLASSES: usize = 5;

/// Edges of the signed rest-height classes, in normalised units (bbox diagonal 1): within
/// ±0.03 is level, up to ±0.15 is a little above or below, beyond that far above or below.
pub const HEIGHT_EDGES: [f32; 2] = [0.03, 0.15];

/// The signed rest-height class of a pair whose second node sits `dy` above the first (up is
/// +Y in the normalised frame): 0 far below, 1 below, 2 level, 3 above, 4 far above. NaN
/// counts as level.
pub fn height_class(dy: f32) -> usize {
    let [near, far] = HEIGHT_EDGES;
    if dy > far {
        4
    } else if dy > near {
        3
    } else if dy < -far {
        0
    } else if dy < -near {
        1
    } else {
        2
    }
}

/// Number of lateral classes ([`lateral_class`]).
pub const LATERAL_CLASSES: usize = 4;

/// Half-width of the mid-plane band, in normalised units (bbox diagonal 1): a rest node with
/// |x| below this lies on the mid-plane (a spine, a head, a tail), not on a side. Twice the
/// mirror map's match tolerance, so a mid-plane node that the map pairs with itself is
/// central here too.
pub const MIDLINE_HALF_WIDTH: f32 = 2.0 * crate::data::mirror::MIRROR_MATCH_TOLERANCE;

/// The lateral class of a pair whose rest positions have lateral coordinates `xi` and `xj`
/// (glTF rigs face +Z, so x is left–right and the mid-plane is x = 0), `partners` when j is
/// i's mirror partner ([`crate::data::mirror::mirror_map`]) and not i itself:
/// 0 when either lies on the mid-plane ([`MIDLINE_HALF_WIDTH`]; NaN counts as on it),
/// 1 both on the same side, 2 on opposite sides, 3 mirror partners (first match wins, so
/// partners are 3 wherever they sit).
pub fn lateral_class(xi: f32, xj: f32, partners: bool) -> usize {
    let sided = |x: f32| x.abs() >= MIDLINE_HALF_WIDTH;
    if partners {
        3
    } else if !(sided(xi) && sided(xj)) {
        0
    } else if (xi > 0.0) == (xj > 0.0) {
        1
    } else {
        2
    }
}

/// Which relation classes the attention reads for every ordered node pair (i, j): its hop
/// distance clipped at `max_hops` (classes `0..=max_hops`), its edge type (the next
/// [`EdgeType::COUNT`]) and, when `spatial_buckets > 0`, the bucket of the distance between
/// the two rest positions ([`spatial_bucket`], the next `spatial_buckets` classes) and, when
/// `height` is set, the signed height of j's rest position above i's ([`height_class`], the
/// next [`HEIGHT_CLASSES`]), when `lateral` is set, the sides of the mid-plane the two lie on
/// ([`lateral_class`], the next [`LATERAL_CLASSES`]), and when `forward` is set, how far j's
/// rest position sits in front of i's (+Z; [`height_class`]'s edges along z, the last
/// [`HEIGHT_CLASSES`]).
///
/// Why the distance: hops see only the hierarchy, and some rigs hang bones that move
/// together far apart in it (IK foot bones under the root sit on the leg's end, 1 hop from the
/// root and many from the leg). Nearness in the rest pose is the same kind of fact on every
/// skeleton. Why the height: the distance is symmetric, so it cannot say which of two near
/// bones is the foot on the ground; up is the one direction every normalised rig shares.
/// Why the sides and the front: a gait's phases go by limb pairs, left against right and fore
/// against hind, and neither the hierarchy nor the distance says which limb is whose partner.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RelationKinds {
    /// Hop distances are clipped here.
    pub max_hops: usize,
    /// How the trees of a forest relate.
    pub links: RootLinks,
    /// Number of rest-distance buckets; 0 leaves the distance out.
    pub spatial_buckets: usize,
    /// Adds the signed rest-height classes.
    pub height: bool,
    /// Adds the lateral (mid-plane side and mirror-partner) classes.
    pub lateral: bool,
    /// Adds the signed rest front-to-back classes.
    pub forward: bool,
}

impl RelationKinds {
    /// Hop distance and edge type only (every model before the distance existed).
    pub fn topological(max_hops: usize, links: RootLinks) -> Self {
        Self {
            max_hops,
            links,
            spatial_buckets: 0,
            height: false,
            lateral: false,
            forward: false,
        }
    }

    /// Number of relation classes R.
    pub fn count(&self) -> usize {
        self.forward_offset() + if self.forward { HEIGHT_CLASSES } else { 0 }
    }

    /// Classes per pair: 2, plus one each for the distance, the height, the sides and the
    /// front.
    pub fn per_pair(&self) -> usize {
        2 + usize::from(self.spatial_buckets > 0)
            + usize::from(self.height)
            + usize::from(self.lateral)
            + usize::from(self.forward)
    }

    /// Index of the first distance class: after the hop and edge-type classes.
    pub fn spatial_offset(&self) -> usize {
        self.max_hops + 1 + EdgeType::COUNT
    }

    /// Index of the first height class: after the distance classes.
    pub fn height_offset(&self) -> usize {
        self.spatial_offset() + self.spatial_buckets
    }

    /// Index of the first lateral class: after the height classes.
    pub fn lateral_offset(&self) -> usize {
        self.height_offset() + if self.height { HEIGHT_CLASSES } else { 0 }
    }

    /// Index of the first front-to-back class: after the lateral classes.
    pub fn forward_offset(&self) -> usize {
        self.lateral_offset() + if self.lateral { LATERAL_CLASSES } else { 0 }
    }
}

/// Everything the denoiser needs to know about one rig, in normalised units, independent of
/// the network's weights. Build it once per rig; [`super::Denoiser::prepare`] turns it into
/// the network's per-rig cache.
#[derive(Clone, Debug)]
pub struct RigCondition {
    n: usize,
    feature_dim: usize,
    rest: Vec<[f32; 3]>,
    features: Vec<f32>,
    parents: Vec<Option<usize>>,
    /// Unclipped hop distances, row-major n×n; `u16::MAX` for nodes in different trees.
    hops: Vec<u16>,
    /// Edge types, row-major n×n.
    edges: Vec<EdgeType>,
    /// Per node, its depth below its tree's root and that root's index.
    depth_root: Vec<(u16, usize)>,
    rest_t: Tensor,
    features_t: Tensor,
}

impl RigCondition {
    /// Builds the condition of one rig.
    ///
    /// - `rest`: the normalised rest position of every node.
    /// - `features`: per node, its normalised feature vector (all of one length).
    /// - `parents`: per node, the index of its parent node (a forest: no cycles).
    ///
    /// Errors name the field and index of the first bad value.
    pub fn new(
        rest: &[[f32; 3]],
        features: &[Vec<f32>],
        parents: &[Option<usize>],
        device: &Device,
    ) -> Result<Self, NetError> {
        let n = rest.len();
        let input = |field: &'static str, msg: String| NetError::Input { field, msg };
        if n == 0 {
            return Err(input("rest", "a rig needs at least one node".into()));
        }
        if n > MAX_NODES {
            return Err(input(
                "rest",
                format!("{n} nodes exceed the limit of {MAX_NODES}"),
            ));
        }
        if features.len() != n {
            return Err(input(
                "features",
                format!("has {} rows for {n} nodes", features.len()),
            ));
        }
        if parents.len() != n {
            return Err(input(
                "parents",
                format!("has {} entries for {n} nodes", parents.len()),
            ));
        }
        if let Some(i) = rest.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(input(
                "rest",
                format!("node {i} has a non-finite coordinate"),
            ));
        }
        let feature_dim = features.first().map_or(0, Vec::len);
        let mut flat = Vec::with_capacity(n * feature_dim);
        for (i, f) in features.iter().enumerate() {
            if f.len() != feature_dim {
                return Err(input(
                    "features",
                    format!("node {i} has {} values, node 0 has {feature_dim}", f.len()),
                ));
            }
            if let Some(k) = f.iter().position(|v| !v.is_finite()) {
                return Err(input(
                    "features",
                    format!("node {i} value {k} is not finite"),
                ));
            }
            flat.extend_from_slice(f);
        }
        let children = children_of(parents)?;
        let hops = hop_distances(parents, &children);
        let edges = edge_types(parents, &children);
        let depth_root = depths_and_roots(parents);
        let rest_flat: Vec<f32> = rest.iter().flatten().copied().collect();
        let rest_t = Tensor::from_vec(rest_flat, (n, 3), device)?;
        let features_t = Tensor::from_vec(flat.clone(), (n, feature_dim), device)?;
        Ok(Self {
            n,
            feature_dim,
            rest: rest.to_vec(),
            features: flat,
            parents: parents.to_vec(),
            hops,
            edges,
            depth_root,
            rest_t,
            features_t,
        })
    }

    /// A copy whose features are zeroed (the normalised mean) for every node with
    /// `keep[i] == false`: the trainer's feature dropout.
    pub fn with_features_kept(&self, keep: &[bool]) -> Result<Self, NetError> {
        if keep.len() != self.n {
            return Err(NetError::Input {
                field: "keep",
                msg: format!("has {} entries for {} nodes", keep.len(), self.n),
            });
        }
        let mut out = self.clone();
        for (i, k) in keep.iter().enumerate() {
            if !k {
                let row = i * self.feature_dim..(i + 1) * self.feature_dim;
                if let Some(s) = out.features.get_mut(row) {
                    s.fill(0.0);
                }
            }
        }
        out.features_t = Tensor::from_vec(
            out.features.clone(),
            (self.n, self.feature_dim),
            self.rest_t.device(),
        )?;
        Ok(out)
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false: a condition has at least one node.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Feature length.
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    /// Normalised rest positions.
    pub fn rest(&self) -> &[[f32; 3]] {
        &self.rest
    }

    /// Parent of every node.
    pub fn parents(&self) -> &[Option<usize>] {
        &self.parents
    }

    /// Rest positions as an `[n, 3]` tensor.
    pub fn rest_tensor(&self) -> &Tensor {
        &self.rest_t
    }

    /// Features as an `[n, feature_dim]` tensor.
    pub fn features_tensor(&self) -> &Tensor {
        &self.features_t
    }

    /// Hop distance of (i, j), clipped at `max_hops` (nodes in different trees get
    /// `max_hops`: [`RootLinks::Separate`]). `None` when an index is out of range.
    pub fn hop(&self, i: usize, j: usize, max_hops: usize) -> Option<usize> {
        self.relation(i, j, max_hops, RootLinks::Separate)
            .map(|r| r.0)
    }

    /// Edge type of (i, j) under [`RootLinks::Separate`]. `None` when an index is out of
    /// range.
    pub fn edge(&self, i: usize, j: usize) -> Option<EdgeType> {
        self.relation(i, j, 1, RootLinks::Separate).map(|r| r.1)
    }

    fn index(&self, i: usize, j: usize) -> Option<usize> {
        (i < self.n && j < self.n).then_some(i * self.n + j)
    }

    /// Hop distance (clipped at `max_hops`) and edge type of pair (i, j), both in range,
    /// under `links`.
    fn pair(&self, i: usize, j: usize, max_hops: usize, links: RootLinks) -> (usize, EdgeType) {
        let p = i * self.n + j;
        let (mut hop, mut edge) = (usize::from(self.hops[p]), self.edges[p]);
        if links == RootLinks::Siblings && self.hops[p] == u16::MAX {
            let ((di, ri), (dj, rj)) = (self.depth_root[i], self.depth_root[j]);
            hop = usize::from(di) + usize::from(dj) + 2;
            if i == ri && j == rj {
                edge = EdgeType::Sibling;
            }
        }
        (hop.min(max_hops), edge)
    }

    /// Every node's mirror partner ([`crate::data::mirror::mirror_map`] of the rest pose),
    /// `None` for an asymmetric rig: what the lateral classes' partner class reads. Worked
    /// out once per table, not per pair, as the map is O(n²).
    fn mirror_partners(&self, kinds: RelationKinds) -> Option<Vec<usize>> {
        if !kinds.lateral {
            return None;
        }
        let rest: Vec<glam::Vec3> = self.rest.iter().map(|&p| glam::Vec3::from(p)).collect();
        crate::data::mirror::mirror_map(&rest, &self.parents)
    }

    /// The relation classes of pair (i, j): `[hop class, max_hops + 1 + edge type, then the
    /// distance, height, lateral and front-to-back classes when present]`; only the first
    /// [`RelationKinds::per_pair`] are meaningful (the rest are 0). `partners` is
    /// [`Self::mirror_partners`].
    fn classes(
        &self,
        i: usize,
        j: usize,
        kinds: RelationKinds,
        partners: Option<&[usize]>,
    ) -> [usize; 6] {
        let (hop, edge) = self.pair(i, j, kinds.max_hops, kinds.links);
        let (a, b) = (self.rest[i], self.rest[j]);
        let mut out = [hop, kinds.max_hops + 1 + edge as usize, 0, 0, 0, 0];
        let mut next = 2;
        let mut push = |class: usize| {
            out[next] = class;
            next += 1;
        };
        if kinds.spatial_buckets > 0 {
            let d2: f32 = (0..3).map(|k| (a[k] - b[k]) * (a[k] - b[k])).sum();
            push(kinds.spatial_offset() + spatial_bucket(d2.sqrt(), kinds.spatial_buckets));
        }
        if kinds.height {
            push(kinds.height_offset() + height_class(b[1] - a[1]));
        }
        if kinds.lateral {
            let partner = i != j && partners.is_some_and(|m| m.get(i) == Some(&j));
            push(kinds.lateral_offset() + lateral_class(a[0], b[0], partner));
        }
        if kinds.forward {
            push(kinds.forward_offset() + height_class(b[2] - a[2]));
        }
        out
    }

    /// Hop distance and edge type of (i, j) under `links`, the hop clipped at `max_hops`.
    /// `None` when an index is out of range.
    pub fn relation(
        &self,
        i: usize,
        j: usize,
        max_hops: usize,
        links: RootLinks,
    ) -> Option<(usize, EdgeType)> {
        self.index(i, j)?;
        Some(self.pair(i, j, max_hops, links))
    }

    /// The relation multi-hot tables for the attention, each `[n, R, n]` with
    /// R = [`RelationKinds::count`] classes (hop one-hot, edge-type one-hot, then the
    /// distance, height, lateral and front-to-back one-hots when present; every pair has
    /// exactly [`RelationKinds::per_pair`] ones). Errors when the kinds have more than 255
    /// classes, as the fused attention's class index does:
    /// - `query[i, r, j]` = 1 when pair (i, j) has class r (used as a batch over i);
    /// - `key[j, r, i]`   = 1 when pair (i, j) has class r (used as a batch over j).
    pub fn relation_tables(&self, kinds: RelationKinds) -> Result<(Tensor, Tensor), NetError> {
        self.tables_from_index(&self.relation_index(kinds)?, kinds)
    }

    /// The multi-hot tables of [`Self::relation_tables`], spread out of an index already
    /// worked out by [`Self::relation_index`] for the same `kinds`, so that a caller needing
    /// both (the denoiser's prepare) classifies every pair, and builds the mirror map, once.
    pub(crate) fn tables_from_index(
        &self,
        index: &[u8],
        kinds: RelationKinds,
    ) -> Result<(Tensor, Tensor), NetError> {
        let (n, r, per) = (self.n, kinds.count(), kinds.per_pair());
        if index.len() != n * n * per {
            return Err(NetError::Input {
                field: "relation_index",
                msg: format!(
                    "{} class entries, expected {n}x{n} pairs x {per} classes",
                    index.len()
                ),
            });
        }
        let mut q = vec![0f32; n * r * n];
        let mut k = vec![0f32; n * r * n];
        for (p, pair) in index.chunks_exact(per).enumerate() {
            let (i, j) = (p / n, p % n);
            for &c in pair {
                let c = usize::from(c);
                q[(i * r + c) * n + j] = 1.0;
                k[(j * r + c) * n + i] = 1.0;
            }
        }
        let device = self.rest_t.device();
        Ok((
            Tensor::from_vec(q, (n, r, n), device)?,
            Tensor::from_vec(k, (n, r, n), device)?,
        ))
    }
}

impl RigCondition {
    /// The relation classes of every pair as indices into the R relation embeddings,
    /// row-major n×n, [`RelationKinds::per_pair`] per pair (what the fused attention reads
    /// instead of the one-hot tables).
    pub(crate) fn relation_index(&self, kinds: RelationKinds) -> Result<Vec<u8>, NetError> {
        if kinds.count() > usize::from(u8::MAX) {
            return Err(NetError::Config {
                field: "max_hops",
                msg: format!("{} relation classes are too many", kinds.count()),
            });
        }
        let n = self.n;
        let per = kinds.per_pair();
        let mut out = Vec::with_capacity(n * n * per);
        let partners = self.mirror_partners(kinds);
        for p in 0..n * n {
            // Classes are below 255, checked above.
            out.extend(
                self.classes(p / n, p % n, kinds, partners.as_deref())[..per]
                    .iter()
                    .map(|&c| c as u8),
            );
        }
        Ok(out)
    }
}

/// Children lists; checks that parents index existing nodes and form a forest.
fn children_of(parents: &[Option<usize>]) -> Result<Vec<Vec<usize>>, NetError> {
    let n = parents.len();
    let mut children = vec![Vec::new(); n];
    for (i, p) in parents.iter().enumerate() {
        if let Some(p) = *p {
            if p >= n {
                return Err(NetError::Input {
                    field: "parents",
                    msg: format!("node {i} has parent {p}, but there are only {n} nodes"),
                });
            }
            if p == i {
                return Err(NetError::Input {
                    field: "parents",
                    msg: format!("node {i} is its own parent"),
                });
            }
            children[p].push(i);
        }
    }
    // Walk up from every node; a walk longer than n means a cycle.
    for start in 0..n {
        let mut cur = start;
        let mut steps = 0;
        while let Some(p) = parents[cur] {
            cur = p;
            steps += 1;
            if steps > n {
                return Err(NetError::Input {
                    field: "parents",
                    msg: format!("node {start} lies on a parent cycle"),
                });
            }
        }
    }
    Ok(children)
}

/// All-pairs hop distances over the undirected skeleton by one BFS per node: O(n²).
fn hop_distances(parents: &[Option<usize>], children: &[Vec<usize>]) -> Vec<u16> {
    let n = parents.len();
    let mut out = vec![u16::MAX; n * n];
    let mut queue = std::collections::VecDeque::with_capacity(n);
    for s in 0..n {
        let row = &mut out[s * n..(s + 1) * n];
        row[s] = 0;
        queue.clear();
        queue.push_back(s);
        while let Some(u) = queue.pop_front() {
            let next = row[u].saturating_add(1);
            for &v in parents[u].iter().chain(&children[u]) {
                if row[v] == u16::MAX {
                    row[v] = next;
                    queue.push_back(v);
                }
            }
        }
    }
    out
}

/// Per node, its depth below the root of its tree and that root's index.
fn depths_and_roots(parents: &[Option<usize>]) -> Vec<(u16, usize)> {
    (0..parents.len())
        .map(|i| {
            let (mut cur, mut depth) = (i, 0u16);
            // The forest was checked for cycles, so every walk ends at a root.
            while let Some(p) = parents[cur] {
                cur = p;
                depth = depth.saturating_add(1);
            }
            (depth, cur)
        })
        .collect()
}

fn edge_types(parents: &[Option<usize>], children: &[Vec<usize>]) -> Vec<EdgeType> {
    let n = parents.len();
    let mut out = vec![EdgeType::None; n * n];
    for i in 0..n {
        for j in 0..n {
            out[i * n + j] = if i == j {
                EdgeType::SelfLoop
            } else if parents[i] == Some(j) {
                EdgeType::Parent
            } else if parents[j] == Some(i) {
                EdgeType::Child
            } else if parents[i].is_some() && parents[i] == parents[j] {
                EdgeType::Sibling
            } else if children[j].is_empty() {
                EdgeType::EndEffector
            } else {
                EdgeType::None
            };
        }
    }
    out
}
