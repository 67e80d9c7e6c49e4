//! Truncated signed distance fusion of depth maps on a sparse block grid.
//!
//! The arithmetic follows `Open3D`'s legacy `ScalableTSDFVolume` (the
//! reference's fusion) step for step, in the same `f32` precision, so that
//! `paper` mode reproduces the reference's surface: blocks of 16³ voxels
//! are allocated around stride-4 depth samples (± `sdf_trunc`), a block is
//! integrated with a view only if that view touched it, the signed distance
//! is measured along the ray (depth difference × the pixel's ray-length
//! multiplier), truncated at `sdf_trunc` in front and skipped beyond
//! `-sdf_trunc` behind, and weights count observations. Surface points are
//! the zero crossings between face-adjacent voxels whose |tsdf| < 0.98.
//!
//! `integrate` may be restricted to a box (region of interest): only blocks
//! touched by depth samples inside it are allocated. A voxel's value does
//! not depend on which other blocks exist, so inside the region the surface
//! is identical to the full volume's.

use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Matrix4, Point3, Vector3};

use super::camera::{Distortion, PinholeCamera};

/// A multiply-rotate hasher for small integer keys (block coordinates):
/// `SipHash`'s `DoS` resistance buys nothing here and costs most of the time
/// spent deciding which blocks a frame touches.
#[derive(Default, Clone, Copy)]
pub struct BlockHasher(u64);

impl Hasher for BlockHasher {
    fn finish(&self) -> u64 {
        // `MurmurHash3`'s finaliser: the table indexes by the low bits,
        // which the multiply alone leaves to the last word.
        let mut h = self.0;
        h ^= h >> 33;
        h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
        h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        h ^ (h >> 33)
    }
    fn write(&mut self, bytes: &[u8]) {
        // Integer keys arrive as their bytes (`[i32; 3]` hashes as one
        // 12-byte slice): a word at a time, not a byte.
        let mut words = bytes.chunks_exact(4);
        for w in &mut words {
            self.write_u64(u64::from(u32::from_le_bytes(
                w.try_into().expect("4 bytes"),
            )));
        }
        for &b in words.remainder() {
            self.write_u64(u64::from(b));
        }
    }
    fn write_i32(&mut self, i: i32) {
        self.write_u64(u64::from(i as u32));
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
}

/// Maps and sets keyed by block (or other small integer) coordinates.
pub type BlockMap<V> = HashMap<[i32; 3], V, BuildHasherDefault<BlockHasher>>;
pub type BlockSet = HashSet<[i32; 3], BuildHasherDefault<BlockHasher>>;

/// Largest voxels-per-block edge accepted.
const MAX_RES: usize = 64;

/// Fusion parameters (defaults are the reference's).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TsdfParams {
    /// Voxel edge, metres (reference: 1/512 m).
    pub voxel_m: f64,
    /// Truncation distance, metres (reference: 0.04 m).
    pub sdf_trunc_m: f64,
    /// Depth beyond this is ignored, metres (reference: 4 m).
    pub depth_trunc_m: f64,
    /// Voxels per block edge (reference: 16).
    pub block_resolution: usize,
    /// Pixel stride of the samples that decide which blocks exist (reference: 4).
    pub depth_sampling_stride: usize,
}

impl Default for TsdfParams {
    fn default() -> Self {
        Self {
            voxel_m: 1.0 / 512.0,
            sdf_trunc_m: 0.04,
            depth_trunc_m: 4.0,
            block_resolution: 16,
            depth_sampling_stride: 4,
        }
    }
}

/// One depth map to fuse.
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Intrinsics of the depth image.
    pub camera: PinholeCamera,
    /// Extrinsic: base frame to this depth image's camera frame.
    pub camera_from_base: Matrix4<f64>,
    /// Raw depth, row-major, `camera.width × camera.height`; 0 = no data.
    pub raw: &'a [u16],
    /// Metres per raw unit.
    pub scale_m: f64,
}

/// One block to integrate: the block, its key, its column mask.
type Work<'b, 'm> = (&'b mut Block, [i32; 3], Option<&'m [bool]>);

/// A depth map ready for the kernel ([`Tsdf::prepare_frame`]), owned so
/// that it can be integrated into more blocks later.
#[derive(Debug, Clone)]
pub struct PreparedFrame {
    depth_mult: Vec<[f32; 2]>,
    camera: PinholeCamera,
    camera_from_base: Matrix4<f64>,
}

/// A raw depth sample in metres as fusion takes it (`Open3D`'s
/// `ConvertDepthToFloatImage`): divided by the depth scale in f32; `None`
/// for no data or at or beyond `trunc_m` (compared in f64).
#[must_use]
pub fn fused_depth_m(raw: u16, scale_m: f64, trunc_m: f64) -> Option<f32> {
    let d = f32::from(raw) / (1.0 / scale_m) as f32;
    (d > 0.0 && f64::from(d) < trunc_m).then_some(d)
}

/// An axis-aligned box in the base frame (a bound may be infinite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiBox {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl RoiBox {
    #[must_use]
    pub fn contains(&self, x: f64, y: f64, z: f64) -> bool {
        [x, y, z]
            .iter()
            .zip(self.min.iter().zip(&self.max))
            .all(|(v, (lo, hi))| v >= lo && v <= hi)
    }
}

#[derive(Debug, Clone)]
struct Block {
    tsdf: Vec<f32>,
    /// Observations per voxel. `Open3D`'s weights are floats, but every one
    /// is a whole count of frames, which a byte holds exactly (and
    /// converts to the same float): 5 bytes a voxel instead of 8. A voxel
    /// column refuses a 256th integration
    /// ([`TsdfError::TooManyObservations`]).
    weight: Vec<u8>,
    /// Integrations of each `(x, y)` voxel column so far (index `x·res +
    /// y`): an upper bound on its voxels' weights.
    column_integrations: Vec<u8>,
    /// Some voxel has |tsdf| < 0.98: the block can hold surface points.
    near_surface: bool,
}

/// A sparse TSDF volume.
#[derive(Debug, Clone)]
pub struct Tsdf {
    params: TsdfParams,
    /// The most blocks this volume may hold.
    max_blocks: usize,
    unit_m: f64,
    map: BlockMap<usize>,
    keys: Vec<[i32; 3]>,
    blocks: Vec<Block>,
}

/// What went wrong fusing a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TsdfError {
    #[error("depth buffer has {got} pixels, the camera is {w}x{h}")]
    SizeMismatch { got: usize, w: u32, h: u32 },
    /// The kernel indexes pixels in 32 bits.
    #[error("a {w}x{h} depth image has 2³¹ pixels or more")]
    ImageTooLarge { w: u32, h: u32 },
    #[error("extrinsic is singular")]
    SingularExtrinsic,
    #[error("invalid parameters: {0}")]
    Params(String),
    #[error("fusion would hold more than {blocks} blocks of voxels (the memory budget)")]
    TooLarge { blocks: usize },
    #[error("a voxel column has been integrated {MAX_OBSERVATIONS} times: the volume counts at most that many observations per voxel")]
    TooManyObservations,
}

/// For each 8-bit lane mask, the word whose byte `l` is 1 where bit `l` is
/// set.
const LANE_ONES: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut m = 0;
    while m < 256 {
        let mut l = 0;
        while l < 8 {
            if m & (1 << l) != 0 {
                t[m] |= 1 << (8 * l);
            }
            l += 1;
        }
        m += 1;
    }
    t
};

/// The most frames a voxel may observe (its weight is a byte).
pub const MAX_OBSERVATIONS: u8 = u8::MAX;

/// Bytes of one voxel: its f32 TSDF and its byte of weight.
const VOXEL_BYTES: usize = 5;

/// The voxel data a volume may hold (bytes): fusion that would allocate
/// more fails with [`TsdfError::TooLarge`] instead of exhausting memory.
/// Two D415 views of a torso at the reference's 1/512 m voxels hold about
/// 40 MiB (default mode's region); paper mode's whole scene 0.29 GiB on
/// atp-vitpose-01 and ~0.7 GiB on a rendered cell (its floor within
/// the 4 m depth cut-off), hence 4 GiB.
pub const MAX_VOXEL_BYTES: usize = 1 << 32;

impl TsdfParams {
    /// Ranges: a voxel of 0.5 mm to 5 cm, a truncation above one voxel and
    /// at most four blocks (a sample then touches at most 10³ blocks), depth
    /// cut off within 20 m.
    pub fn validate(&self) -> Result<(), TsdfError> {
        let block_m = self.voxel_m * self.block_resolution as f64;
        let ok = (0.0005..=0.05).contains(&self.voxel_m)
            && (2..=MAX_RES).contains(&self.block_resolution)
            && self.sdf_trunc_m > self.voxel_m
            && self.sdf_trunc_m <= 4.0 * block_m
            && self.depth_trunc_m > 0.0
            && self.depth_trunc_m <= 20.0
            && (1..=64).contains(&self.depth_sampling_stride);
        if ok {
            Ok(())
        } else {
            Err(TsdfError::Params(format!(
                "{self:?}: voxel_m must be in [0.0005, 0.05] m, block_resolution in [2, {MAX_RES}], \
                 sdf_trunc_m above voxel_m and at most 4 blocks ({:.3} m), depth_trunc_m in (0, 20] m, \
                 depth_sampling_stride in [1, 64]",
                4.0 * block_m
            )))
        }
    }
}

impl Tsdf {
    pub fn new(params: TsdfParams) -> Result<Self, TsdfError> {
        Self::with_voxel_budget(params, MAX_VOXEL_BYTES)
    }

    /// A volume holding at most `bytes` of voxel data (at most
    /// [`MAX_VOXEL_BYTES`]).
    pub fn with_voxel_budget(params: TsdfParams, bytes: usize) -> Result<Self, TsdfError> {
        params.validate()?;
        Ok(Self {
            params,
            max_blocks: bytes.min(MAX_VOXEL_BYTES) / (params.block_resolution.pow(3) * VOXEL_BYTES),
            unit_m: params.voxel_m * params.block_resolution as f64,
            map: BlockMap::default(),
            keys: Vec::new(),
            blocks: Vec::new(),
        })
    }

    #[must_use]
    pub fn params(&self) -> &TsdfParams {
        &self.params
    }

    /// Number of allocated blocks.
    #[must_use]
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Bytes held by voxel data.
    #[must_use]
    pub fn memory_bytes(&self) -> usize {
        let r = self.params.block_resolution;
        self.blocks.len() * r * r * r * VOXEL_BYTES
    }

    fn locate(&self, p: &Point3<f64>) -> [i32; 3] {
        [
            (p.x / self.unit_m).floor() as i32,
            (p.y / self.unit_m).floor() as i32,
            (p.z / self.unit_m).floor() as i32,
        ]
    }

    fn open_block(&mut self, key: [i32; 3]) -> usize {
        if let Some(&i) = self.map.get(&key) {
            return i;
        }
        let n = self.params.block_resolution.pow(3);
        let i = self.blocks.len();
        self.blocks.push(Block {
            tsdf: vec![0.0; n],
            weight: vec![0; n],
            column_integrations: vec![0; self.params.block_resolution.pow(2)],
            near_surface: false,
        });
        self.keys.push(key);
        self.map.insert(key, i);
        i
    }

    /// Fuse one depth map. With `roi`, only blocks near depth samples inside
    /// the box are allocated. `threads` ≥ 1.
    pub fn integrate(
        &mut self,
        frame: &DepthFrame<'_>,
        roi: Option<&RoiBox>,
        threads: usize,
    ) -> Result<(), TsdfError> {
        let prepared = self.prepare_frame(frame)?;
        let touched = self.touched_blocks(frame, roi)?;
        let all: Vec<([i32; 3], Option<Vec<bool>>)> =
            touched.into_iter().map(|k| (k, None)).collect();
        self.integrate_prepared(&prepared, &all, threads)
    }

    /// The depth map as the kernel reads it: metres (`Open3D`'s float image,
    /// truncated) beside each pixel's ray-length multiplier.
    pub fn prepare_frame(&self, frame: &DepthFrame<'_>) -> Result<PreparedFrame, TsdfError> {
        let (w, h) = (frame.camera.width as usize, frame.camera.height as usize);
        if frame.raw.len() != w * h {
            return Err(TsdfError::SizeMismatch {
                got: frame.raw.len(),
                w: frame.camera.width,
                h: frame.camera.height,
            });
        }
        if w * h > i32::MAX as usize {
            return Err(TsdfError::ImageTooLarge {
                w: frame.camera.width,
                h: frame.camera.height,
            });
        }
        frame
            .camera_from_base
            .try_inverse()
            .ok_or(TsdfError::SingularExtrinsic)?;
        // Depth in metres as Open3D's float image (`ConvertDepthToFloatImage`):
        // the raw value divided by the depth scale in f32, then compared,
        // as an f32 against the f64 truncation, `>=` (a raw 1150 at a 1.15 m
        // truncation is 1.15f32 = 1.14999998 < 1.15 and is kept; comparing
        // in f32 dropped it, and every pixel at exactly the truncation).
        let trunc = self.params.depth_trunc_m;
        let cam = &frame.camera;
        let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
        let (ifx, ify) = (1.0 / fx, 1.0 / fy);
        let xx: Vec<f32> = (0..w).map(|u| (u as f32 - cx) * ifx).collect();
        let yy: Vec<f32> = (0..h).map(|v| (v as f32 - cy) * ify).collect();
        // Row by row: a pixel's (u, v) without an integer division each.
        let mut depth_mult: Vec<[f32; 2]> = Vec::with_capacity(w * h);
        for (row, &y) in frame.raw.chunks_exact(w).zip(&yy) {
            let y2 = y * y;
            depth_mult.extend(row.iter().zip(&xx).map(|(&r, &x)| {
                let d = fused_depth_m(r, frame.scale_m, trunc).unwrap_or(0.0);
                [d, (1.0 + x * x + y2).sqrt()]
            }));
        }
        Ok(PreparedFrame {
            depth_mult,
            camera: *cam,
            camera_from_base: frame.camera_from_base,
        })
    }

    /// The blocks a depth map touches (`Open3D`'s rule: each stride-th depth
    /// sample, inside `roi` when given, opens the blocks within
    /// `sdf_trunc` of it), checked against the voxel budget with the
    /// blocks already held.
    pub fn touched_blocks(
        &self,
        frame: &DepthFrame<'_>,
        roi: Option<&RoiBox>,
    ) -> Result<Vec<[i32; 3]>, TsdfError> {
        let (w, h) = (frame.camera.width as usize, frame.camera.height as usize);
        if frame.raw.len() != w * h {
            return Err(TsdfError::SizeMismatch {
                got: frame.raw.len(),
                w: frame.camera.width,
                h: frame.camera.height,
            });
        }
        let base_from_camera = frame
            .camera_from_base
            .try_inverse()
            .ok_or(TsdfError::SingularExtrinsic)?;
        let trunc = self.params.depth_trunc_m;
        let cam = &frame.camera;
        let t = self.params.sdf_trunc_m;
        let stride = self.params.depth_sampling_stride;
        // Samples a few pixels apart mostly span the same block range:
        // collect distinct ranges first, then expand each once.
        let mut ranges: HashSet<[i32; 6], BuildHasherDefault<BlockHasher>> = HashSet::default();
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                let Some(d) = fused_depth_m(frame.raw[v * w + u], frame.scale_m, trunc) else {
                    continue;
                };
                let z = f64::from(d);
                let pc = nalgebra::Vector4::new(
                    (u as f64 - cam.cx) * z / cam.fx,
                    (v as f64 - cam.cy) * z / cam.fy,
                    z,
                    1.0,
                );
                let pb = base_from_camera * pc;
                if let Some(b) = roi {
                    if !b.contains(pb.x, pb.y, pb.z) {
                        continue;
                    }
                }
                let lo = self.locate(&Point3::new(pb.x - t, pb.y - t, pb.z - t));
                let hi = self.locate(&Point3::new(pb.x + t, pb.y + t, pb.z + t));
                ranges.insert([lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]]);
            }
        }
        let mut touched = BlockSet::default();
        let budget = self.max_blocks;
        let mut new_blocks = 0usize;
        for r in ranges {
            for bx in r[0]..=r[3] {
                for by in r[1]..=r[4] {
                    for bz in r[2]..=r[5] {
                        let key = [bx, by, bz];
                        if touched.insert(key) && !self.map.contains_key(&key) {
                            new_blocks += 1;
                        }
                    }
                }
            }
            // Checked as the set grows: it must not itself exhaust memory.
            if self.blocks.len() + new_blocks > budget {
                return Err(TsdfError::TooLarge { blocks: budget });
            }
        }
        // In key order: the blocks' order (hence the extracted points')
        // does not depend on the hasher.
        let mut touched: Vec<[i32; 3]> = touched.into_iter().collect();
        touched.sort_unstable();
        Ok(touched)
    }

    /// Integrate a prepared depth map into `blocks` (opened as needed):
    /// each block whole (`None`), or only its `(x, y)` voxel columns marked
    /// in the mask (`res²` entries, index `x·res + y`). A voxel's result
    /// depends only on the depth map and the order of the maps it was
    /// integrated with, not on which other blocks or columns exist.
    pub fn integrate_prepared(
        &mut self,
        frame: &PreparedFrame,
        blocks: &[([i32; 3], Option<Vec<bool>>)],
        threads: usize,
    ) -> Result<(), TsdfError> {
        let r = self.params.block_resolution;
        if blocks
            .iter()
            .any(|(_, m)| m.as_ref().is_some_and(|m| m.len() != r * r))
        {
            return Err(TsdfError::Params(format!(
                "a column mask must have {} entries",
                r * r
            )));
        }
        let new = blocks
            .iter()
            .filter(|(k, _)| !self.map.contains_key(k))
            .count();
        if self.blocks.len() + new > self.max_blocks {
            return Err(TsdfError::TooLarge {
                blocks: self.max_blocks,
            });
        }
        // Before any voxel changes: a refused frame leaves the volume as it was.
        if blocks.iter().any(|(k, mask)| {
            self.map.get(k).is_some_and(|&i| {
                self.blocks[i]
                    .column_integrations
                    .iter()
                    .enumerate()
                    .any(|(c, n)| *n == MAX_OBSERVATIONS && mask.as_ref().is_none_or(|m| m[c]))
            })
        }) {
            return Err(TsdfError::TooManyObservations);
        }
        let mut masks: Vec<Option<&[bool]>> = Vec::new();
        let mut flags: Vec<Option<usize>> = Vec::new();
        for (key, mask) in blocks {
            let i = self.open_block(*key);
            if flags.len() <= i {
                flags.resize(i + 1, None);
            }
            flags[i] = Some(masks.len());
            masks.push(mask.as_deref());
        }
        let cam = &frame.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let kernel = Kernel {
            depth_mult: &frame.depth_mult,
            w,
            h,
            fx: cam.fx as f32,
            fy: cam.fy as f32,
            cx: cam.cx as f32,
            cy: cam.cy as f32,
            ext: frame.camera_from_base.cast::<f32>(),
            camera: *cam,
            voxel: self.params.voxel_m as f32,
            trunc: self.params.sdf_trunc_m as f32,
            res: self.params.block_resolution,
            unit_m: self.unit_m,
        };
        let mut work: Vec<Work<'_, '_>> = self
            .blocks
            .iter_mut()
            .zip(self.keys.iter().copied())
            .enumerate()
            .filter_map(|(i, (b, k))| flags.get(i).copied().flatten().map(|m| (b, k, masks[m])))
            .collect();
        let threads = threads.max(1);
        let chunk = work.len().div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for part in work.chunks_mut(chunk) {
                let kernel = &kernel;
                std::thread::Builder::new()
                    .name("tsdf-integrate".into())
                    .spawn_scoped(s, move || {
                        for (block, key, mask) in part.iter_mut() {
                            kernel.integrate_block(block, *key, *mask);
                        }
                    })
                    .expect("spawning a scoped thread");
            }
        });
        Ok(())
    }

    /// The most blocks this volume may hold.
    #[must_use]
    pub fn max_blocks(&self) -> usize {
        self.max_blocks
    }

    /// Whether block `key` is held.
    #[must_use]
    pub fn has_block(&self, key: &[i32; 3]) -> bool {
        self.map.contains_key(key)
    }

    /// The block holding a base-frame point.
    #[must_use]
    pub fn block_of(&self, p: &Point3<f64>) -> [i32; 3] {
        self.locate(p)
    }

    /// A block's edge (m).
    #[must_use]
    pub fn block_m(&self) -> f64 {
        self.unit_m
    }

    fn voxel(&self, block: usize, x: usize, y: usize, z: usize) -> (f32, f32) {
        let r = self.params.block_resolution;
        let i = (x * r + y) * r + z;
        (
            self.blocks[block].tsdf[i],
            f32::from(self.blocks[block].weight[i]),
        )
    }

    /// Value and weight at integer voxel (x, y, z) of `key`, with x, y, z in
    /// 0..=res (res wraps into the next block); (0, 0) where unallocated.
    fn voxel_across(&self, key: [i32; 3], mut idx: [usize; 3]) -> (f32, f32) {
        let r = self.params.block_resolution;
        let mut k = key;
        for a in 0..3 {
            if idx[a] >= r {
                idx[a] -= r;
                k[a] += 1;
            }
        }
        match self.map.get(&k) {
            Some(&b) => self.voxel(b, idx[0], idx[1], idx[2]),
            None => (0.0, 0.0),
        }
    }

    /// Zero-crossing surface points (`Open3D` `ExtractPointCloud`).
    #[must_use]
    pub fn extract_points(&self, threads: usize) -> Vec<Point3<f64>> {
        let n = self.blocks.len();
        let threads = threads.max(1);
        let chunk = n.div_ceil(threads).max(1);
        let mut parts: Vec<Vec<Point3<f64>>> = Vec::new();
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..n)
                .step_by(chunk)
                .map(|start| {
                    std::thread::Builder::new()
                        .name("tsdf-extract".into())
                        .spawn_scoped(s, move || {
                            let mut out = Vec::new();
                            for b in start..(start + chunk).min(n) {
                                self.extract_block(b, &mut out);
                            }
                            out
                        })
                        .expect("spawning a scoped thread")
                })
                .collect();
            for h in handles {
                parts.push(h.join().unwrap_or_default());
            }
        });
        parts.concat()
    }

    /// The zero-crossing points of one block (what [`Tsdf::extract_points`]
    /// gives for it; they depend on it and the blocks after it along x,
    /// y and z). Empty for a block not held.
    #[must_use]
    pub fn extract_block_points(&self, key: &[i32; 3]) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        if let Some(&b) = self.map.get(key) {
            self.extract_block(b, &mut out);
        }
        out
    }

    fn extract_block(&self, b: usize, out: &mut Vec<Point3<f64>>) {
        self.extract_block_with(b, out, self.params.block_resolution.is_multiple_of(LANES));
    }

    /// A block's points in voxel order (x, then y, then z; per voxel the
    /// axes in order). With `lanes`, eight voxels of a column are first
    /// tested at once for a crossing any axis could give (a necessary
    /// condition of the voxel rule), and only the voxels that pass run the
    /// rule itself, in the same order: the same points in the same order
    /// as without (`lane_extraction_equals_voxel_by_voxel`).
    fn extract_block_with(&self, b: usize, out: &mut Vec<Point3<f64>>, lanes: bool) {
        use wide::{f32x8, CmpGe, CmpLt};
        let r = self.params.block_resolution;
        let vl = self.params.voxel_m;
        let half = vl * 0.5;
        let key = self.keys[b];
        let origin =
            Vector3::new(f64::from(key[0]), f64::from(key[1]), f64::from(key[2])) * self.unit_m;
        let blk = &self.blocks[b];
        if !blk.near_surface {
            return;
        }
        // The blocks after this one along x, y, z (looked up once, not per voxel).
        let next: [Option<&Block>; 3] = std::array::from_fn(|a| {
            let mut k = key;
            k[a] += 1;
            self.map.get(&k).map(|&i| &self.blocks[i])
        });
        let (tsdf, weight) = (&blk.tsdf[..], &blk.weight[..]);
        // Linear index strides of x, y, z (index = (x·r + y)·r + z).
        let stride = [r * r, r, 1];
        let near = |f: f32| (-0.98..0.98).contains(&f);
        // The voxel rule: a point on each axis where this voxel and the next
        // are both observed, both near and of opposite signs.
        let voxel = |x: usize, y: usize, z: usize, out: &mut Vec<Point3<f64>>| {
            let i = (x * r + y) * r + z;
            let (f0, w0) = (tsdf[i], weight[i]);
            if !(w0 != 0 && near(f0)) {
                return;
            }
            let p0 = Vector3::new(
                half + vl * x as f64,
                half + vl * y as f64,
                half + vl * z as f64,
            ) + origin;
            let at = [x, y, z];
            for axis in 0..3 {
                let (f1, w1) = if at[axis] + 1 < r {
                    let j = i + stride[axis];
                    (tsdf[j], weight[j])
                } else {
                    // Index 0 along `axis` in the next block.
                    let j = i - (r - 1) * stride[axis];
                    next[axis].map_or((0.0, 0), |nb| (nb.tsdf[j], nb.weight[j]))
                };
                if w1 != 0 && near(f1) && f0 * f1 < 0.0 {
                    let (r0, r1) = (f0.abs(), f1.abs());
                    let mut p = p0;
                    let p1 = p0[axis] + vl;
                    p[axis] = (p0[axis] * f64::from(r1) + p1 * f64::from(r0)) / f64::from(r0 + r1);
                    out.push(Point3::from(p));
                }
            }
        };
        if !lanes {
            for x in 0..r {
                for y in 0..r {
                    for z in 0..r {
                        voxel(x, y, z, out);
                    }
                }
            }
            return;
        }
        let (near_lo, near_hi) = (f32x8::splat(-0.98), f32x8::splat(0.98));
        let zero = f32x8::splat(0.0);
        let near8 = |f: f32x8| f.cmp_ge(near_lo) & f.cmp_lt(near_hi);
        // An unobserved voxel's value is 0 (set only with its weight), so
        // the sign test alone excludes it: no weight is read here.
        let crossing = |f0: f32x8, f1: [f32; LANES]| {
            let f1 = f32x8::new(f1);
            near8(f1) & (f0 * f1).cmp_lt(zero)
        };
        for x in 0..r {
            for y in 0..r {
                let base = (x * r + y) * r;
                for z0 in (0..r).step_by(LANES) {
                    let i = base + z0;
                    let f0 = f32x8::new(lanes_at(tsdf, i));
                    let c0 = near8(f0);
                    if c0.none() {
                        continue;
                    }
                    // The neighbours' lanes along x and y: in this block, or
                    // index 0 along the axis in the next one (0 where absent).
                    let side = |axis: usize, coord: usize| {
                        if coord + 1 < r {
                            lanes_at(tsdf, i + stride[axis])
                        } else {
                            next[axis].map_or([0.0; LANES], |nb| {
                                lanes_at(&nb.tsdf, i - (r - 1) * stride[axis])
                            })
                        }
                    };
                    let along_z = if z0 + LANES < r {
                        lanes_at(tsdf, i + 1)
                    } else {
                        let mut a = [0.0; LANES];
                        a[..LANES - 1].copy_from_slice(&tsdf[i + 1..i + LANES]);
                        a[LANES - 1] = next[2].map_or(0.0, |nb| nb.tsdf[base]);
                        a
                    };
                    let hit = c0
                        & (crossing(f0, side(0, x))
                            | crossing(f0, side(1, y))
                            | crossing(f0, along_z));
                    let mut bits = hit.move_mask();
                    while bits != 0 {
                        let l = bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        voxel(x, y, z0 + l, out);
                    }
                }
            }
        }
    }

    /// Trilinearly interpolated TSDF at a point (`Open3D` `GetTSDFAt`); 0 where
    /// no block is allocated.
    #[must_use]
    pub fn tsdf_at(&self, p: &Point3<f64>) -> f64 {
        let vl = self.params.voxel_m;
        let r = self.params.block_resolution;
        let pl = p - Vector3::repeat(0.5 * vl);
        let key = self.locate(&pl);
        if !self.map.contains_key(&key) {
            return 0.0;
        }
        let o = Vector3::new(f64::from(key[0]), f64::from(key[1]), f64::from(key[2])) * self.unit_m;
        let g = (pl - o) / vl;
        let mut idx0 = [0usize; 3];
        let mut frac = [0.0; 3];
        for a in 0..3 {
            let i = (g[a].floor() as i64).clamp(0, r as i64 - 1);
            idx0[a] = i as usize;
            frac[a] = g[a] - i as f64;
        }
        // The eight corners in this block (the usual case): one lookup,
        // the values `voxel_across` gives.
        let here = idx0
            .iter()
            .all(|&i| i + 1 < r)
            .then(|| &self.blocks[self.map[&key]].tsdf);
        let f = |dx: usize, dy: usize, dz: usize| {
            let at = [idx0[0] + dx, idx0[1] + dy, idx0[2] + dz];
            f64::from(match here {
                Some(t) => t[(at[0] * r + at[1]) * r + at[2]],
                None => self.voxel_across(key, at).0,
            })
        };
        let [rx, ry, rz] = frac;
        (1.0 - rx)
            * ((1.0 - ry) * ((1.0 - rz) * f(0, 0, 0) + rz * f(0, 0, 1))
                + ry * ((1.0 - rz) * f(0, 1, 0) + rz * f(0, 1, 1)))
            + rx * ((1.0 - ry) * ((1.0 - rz) * f(1, 0, 0) + rz * f(1, 0, 1))
                + ry * ((1.0 - rz) * f(1, 1, 0) + rz * f(1, 1, 1)))
    }

    /// TSDF gradient direction at a point (towards free space, i.e. towards
    /// the cameras that saw it); `None` where the gradient vanishes.
    #[must_use]
    pub fn gradient_normal_at(&self, p: &Point3<f64>) -> Option<Vector3<f64>> {
        let gap = 0.99 * self.params.voxel_m;
        let mut n = Vector3::zeros();
        for a in 0..3 {
            let mut p0 = *p;
            p0[a] -= gap;
            let mut p1 = *p;
            p1[a] += gap;
            n[a] = self.tsdf_at(&p1) - self.tsdf_at(&p0);
        }
        let norm = n.norm();
        (norm > 0.0 && norm.is_finite()).then(|| n / norm)
    }
}

/// SIMD lanes of the voxel update.
const LANES: usize = 8;

/// Eight consecutive values from `i`.
fn lanes_at<T: Copy>(v: &[T], i: usize) -> [T; LANES] {
    // One bounds check and one copy (a vector load), not eight.
    v[i..i + LANES].try_into().expect("eight lanes")
}

/// Per-frame constants of the voxel update.
struct Kernel<'a> {
    /// Per pixel: depth (m) and the ray-length multiplier, side by side so
    /// one cache line serves both.
    depth_mult: &'a [[f32; 2]],
    w: usize,
    h: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    ext: nalgebra::Matrix4<f32>,
    camera: PinholeCamera,
    voxel: f32,
    trunc: f32,
    res: usize,
    unit_m: f64,
}

impl Kernel<'_> {
    /// A block's origin (m, base frame) and the camera-frame step from one
    /// voxel of a column to the next (`z`), in the kernel's f32.
    fn block_frame(&self, key: [i32; 3]) -> ([f64; 3], [f32; 3]) {
        let origin = [
            f64::from(key[0]) * self.unit_m,
            f64::from(key[1]) * self.unit_m,
            f64::from(key[2]) * self.unit_m,
        ];
        let e = &self.ext;
        let step = [
            e[(0, 2)] * self.voxel,
            e[(1, 2)] * self.voxel,
            e[(2, 2)] * self.voxel,
        ];
        (origin, step)
    }

    /// The camera-frame centre of column `(x, y)`'s first voxel (`z` = 0),
    /// in f32 as `Open3D` computes it.
    fn column_start(&self, origin: &[f64; 3], x: usize, y: usize) -> [f32; 3] {
        let half = self.voxel * 0.5;
        let px = (f64::from(half + self.voxel * x as f32) + origin[0]) as f32;
        let py = (f64::from(half + self.voxel * y as f32) + origin[1]) as f32;
        let pz = (f64::from(half) + origin[2]) as f32;
        let e = &self.ext;
        let mut c = [0f32; 3];
        for (i, ci) in c.iter_mut().enumerate() {
            *ci = e[(i, 0)] * px + e[(i, 1)] * py + e[(i, 2)] * pz + e[(i, 3)];
        }
        c
    }

    /// One block's voxel update: eight voxels of a column (consecutive `z`,
    /// contiguous in memory) at a time in SIMD lanes where the depth stream
    /// is undistorted and the block's side a multiple of eight. Each lane
    /// does the scalar path's f32 operations in the same order (IEEE
    /// arithmetic is lane-wise; Rust never contracts to FMA) and the voxel
    /// centres are the scalar path's step-by-step sums, so the result is
    /// the same to the bit (`simd_kernel_equals_scalar`).
    fn integrate_block(&self, block: &mut Block, key: [i32; 3], columns: Option<&[bool]>) {
        for (c, n) in block.column_integrations.iter_mut().enumerate() {
            if columns.is_none_or(|m| m[c]) {
                // Checked below the limit before the frame (`integrate_prepared`).
                *n = n.saturating_add(1);
            }
        }
        if self.camera.distortion == Distortion::None && self.res.is_multiple_of(LANES) {
            self.integrate_block_lanes(block, key, columns);
        } else {
            self.integrate_block_scalar(block, key, columns);
        }
    }

    #[allow(clippy::too_many_lines)]
    fn integrate_block_lanes(&self, block: &mut Block, key: [i32; 3], columns: Option<&[bool]>) {
        use wide::{f32x8, i32x8, CmpEq, CmpGe, CmpGt, CmpLt};
        let r = self.res;
        let (origin, step) = self.block_frame(key);
        let (fx, fy) = (f32x8::splat(self.fx), f32x8::splat(self.fy));
        let (cx, cy) = (f32x8::splat(self.cx), f32x8::splat(self.cy));
        let halfpx = f32x8::splat(0.5);
        let lo = f32x8::splat(0.0001);
        let safe_w = f32x8::splat(self.w as f32 - 0.0001);
        let safe_h = f32x8::splat(self.h as f32 - 0.0001);
        let zero = f32x8::splat(0.0);
        let one = f32x8::splat(1.0);
        let neg_trunc = f32x8::splat(-self.trunc);
        let inv_trunc = f32x8::splat(1.0 / self.trunc);
        let (near_lo, near_hi) = (f32x8::splat(-0.98), f32x8::splat(0.98));
        // Pixel indices fit i32: `prepare_frame` refuses images of 2³¹ pixels.
        let width = i32x8::splat(self.w as i32);
        let dm = self.depth_mult;
        let mut near = f32x8::splat(0.0);
        // The column's voxel centres in the camera frame, z after z.
        let mut col = [vec![0f32; r], vec![0f32; r], vec![0f32; r]];
        for x in 0..r {
            for y in 0..r {
                if columns.is_some_and(|c| !c[x * r + y]) {
                    continue;
                }
                let mut c = self.column_start(&origin, x, y);
                // Accumulated step by step in f32, as Open3D does.
                let [col_x, col_y, col_z] = &mut col;
                for ((x, y), z) in col_x.iter_mut().zip(col_y.iter_mut()).zip(col_z.iter_mut()) {
                    (*x, *y, *z) = (c[0], c[1], c[2]);
                    c[0] += step[0];
                    c[1] += step[1];
                    c[2] += step[2];
                }
                let base = (x * r + y) * r;
                for z0 in (0..r).step_by(LANES) {
                    let lane = |k: usize| f32x8::new(lanes_at(&col[k], z0));
                    let (p0, p1, p2) = (lane(0), lane(1), lane(2));
                    let u = p0 * fx / p2 + cx + halfpx;
                    let v = p1 * fy / p2 + cy + halfpx;
                    let inside = p2.cmp_gt(zero)
                        & u.cmp_ge(lo)
                        & u.cmp_lt(safe_w)
                        & v.cmp_ge(lo)
                        & v.cmp_lt(safe_h);
                    let bits = inside.move_mask();
                    if bits == 0 {
                        continue;
                    }
                    // In range where the mask is set, so the plain truncation
                    // is the scalar path's `as i32`; pixel 0 elsewhere (read,
                    // never used).
                    let pixel = (v.fast_trunc_int() * width + u.fast_trunc_int()).to_array();
                    let pixel: [usize; LANES] = std::array::from_fn(|l| {
                        if bits & (1 << l) != 0 {
                            pixel[l] as usize
                        } else {
                            0
                        }
                    });
                    let d = f32x8::new(std::array::from_fn(|l| dm[pixel[l]][0]));
                    let m = f32x8::new(std::array::from_fn(|l| dm[pixel[l]][1]));
                    let sdf = (d - p2) * m;
                    let valid = inside & d.cmp_gt(zero) & sdf.cmp_gt(neg_trunc);
                    if valid.none() {
                        continue;
                    }
                    let tsdf = (sdf * inv_trunc).min(one);
                    let i = base + z0;
                    let t0 = f32x8::new(lanes_at(&block.tsdf, i));
                    let wb: [u8; LANES] = lanes_at(&block.weight, i);
                    let w0 = f32x8::new(std::array::from_fn(|l| f32::from(wb[l])));
                    // First observation: (t·0 + tsdf)/1 is tsdf exactly; the
                    // scalar path skips the division, the lanes select.
                    let f = w0.cmp_eq(zero).blend(tsdf, (t0 * w0 + tsdf) / (w0 + one));
                    near |= valid & f.cmp_ge(near_lo) & f.cmp_lt(near_hi);
                    block.tsdf[i..i + LANES].copy_from_slice(&valid.blend(f, t0).to_array());
                    // Each valid lane's weight + 1, the eight bytes as one
                    // word: every weight is below 255 (the column's count is
                    // checked before the frame), so no byte carries into the
                    // next — the scalar path's `weight += 1`.
                    let w1 = u64::from_le_bytes(wb) + LANE_ONES[valid.move_mask() as usize];
                    block.weight[i..i + LANES].copy_from_slice(&w1.to_le_bytes());
                }
            }
        }
        // Conservative: once near, a block stays a candidate for extraction.
        block.near_surface |= near.any();
    }

    /// The voxel update one voxel at a time (the definition the lanes
    /// reproduce; also the path for distorted depth streams).
    fn integrate_block_scalar(&self, block: &mut Block, key: [i32; 3], columns: Option<&[bool]>) {
        let r = self.res;
        let (origin, step) = self.block_frame(key);
        let inv_trunc = 1.0 / self.trunc;
        let safe_w = self.w as f32 - 0.0001;
        let safe_h = self.h as f32 - 0.0001;
        let distorted = self.camera.distortion != Distortion::None;
        let mut near = false;
        for x in 0..r {
            for y in 0..r {
                if columns.is_some_and(|c| !c[x * r + y]) {
                    continue;
                }
                let mut c = self.column_start(&origin, x, y);
                let base = (x * r + y) * r;
                // `c` is accumulated step by step in f32, as Open3D does; the
                // step is taken first so that `continue` cannot skip it.
                for z in 0..r {
                    let p = c;
                    c[0] += step[0];
                    c[1] += step[1];
                    c[2] += step[2];
                    if p[2] <= 0.0 {
                        continue;
                    }
                    let (u_f, v_f) = if distorted {
                        // Rare path: depth streams with lens distortion.
                        let pt = nalgebra::Point3::new(
                            f64::from(p[0]),
                            f64::from(p[1]),
                            f64::from(p[2]),
                        );
                        match self.camera.project(&pt) {
                            Some(q) => (q.x as f32 + 0.5, q.y as f32 + 0.5),
                            None => continue,
                        }
                    } else {
                        (
                            p[0] * self.fx / p[2] + self.cx + 0.5,
                            p[1] * self.fy / p[2] + self.cy + 0.5,
                        )
                    };
                    if !(u_f >= 0.0001 && u_f < safe_w && v_f >= 0.0001 && v_f < safe_h) {
                        continue;
                    }
                    // Via i32: in range (checked above), and float→i32 is one
                    // instruction where float→usize is many.
                    let [d, m] =
                        self.depth_mult[(v_f as i32 as usize) * self.w + u_f as i32 as usize];
                    if d <= 0.0 {
                        continue;
                    }
                    let sdf = (d - p[2]) * m;
                    if sdf <= -self.trunc {
                        continue;
                    }
                    let tsdf = (sdf * inv_trunc).min(1.0);
                    let i = base + z;
                    let wt = f32::from(block.weight[i]);
                    // First observation: (t·0 + tsdf)/1 is tsdf exactly; skip the division.
                    let f = if wt == 0.0 {
                        tsdf
                    } else {
                        (block.tsdf[i] * wt + tsdf) / (wt + 1.0)
                    };
                    block.tsdf[i] = f;
                    block.weight[i] += 1;
                    near |= (-0.98..0.98).contains(&f);
                }
            }
        }
        // Conservative: once near, a block stays a candidate for extraction.
        block.near_surface |= near;
    }
}

#[cfg(test)]
mod kernel_tests {
    use super::*;

    type Scene = (
        Vec<[f32; 2]>,
        PinholeCamera,
        Matrix4<f32>,
        f32,
        Vec<[i32; 3]>,
    );

    /// A small camera looking down −z of the base from 0.6 m (base z up),
    /// a depth map with a ramp, holes and a step, and blocks inside,
    /// straddling and outside the frustum.
    fn setup() -> Scene {
        let (w, h) = (64u32, 48u32);
        let cam = PinholeCamera {
            width: w,
            height: h,
            fx: 50.0,
            fy: 51.0,
            cx: 31.7,
            cy: 23.2,
            distortion: Distortion::None,
        };
        let mut depth = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let hole = (u * 7 + v * 3).is_multiple_of(11);
                let step = if u > 40 { 0.03 } else { 0.0 };
                let d = 0.55 + 0.002 * f64::from(v) + step;
                depth.push(if hole {
                    [0.0, 0.0]
                } else {
                    [d as f32, 1.0 + 0.01 * (f64::from(u) / 64.0) as f32]
                });
            }
        }
        // camera_from_base: camera at z = 0.6 looking down (x → x, y → −y, z → −z),
        // a little rotated so that no lane sees a round number.
        let (ca, sa) = (0.07f64.cos(), 0.07f64.sin());
        let ext = Matrix4::new(
            ca, sa, 0.0, 0.01, //
            sa, -ca, 0.0, 0.02, //
            0.0, 0.0, -1.0, 0.6, //
            0.0, 0.0, 0.0, 1.0,
        )
        .cast::<f32>();
        let voxel = 1.0 / 256.0f32;
        let mut keys = Vec::new();
        for bx in -6..6 {
            for by in -5..5 {
                for bz in -1..3 {
                    keys.push([bx, by, bz]);
                }
            }
        }
        (depth, cam, ext, voxel, keys)
    }

    fn run(res: usize, lanes: bool, columns: Option<&[bool]>) -> Vec<(Vec<u32>, Vec<u32>, bool)> {
        let (depth, cam, ext, voxel, keys) = setup();
        let kernel = Kernel {
            depth_mult: &depth,
            w: cam.width as usize,
            h: cam.height as usize,
            fx: cam.fx as f32,
            fy: cam.fy as f32,
            cx: cam.cx as f32,
            cy: cam.cy as f32,
            ext,
            camera: cam,
            voxel,
            trunc: 0.02,
            res,
            unit_m: f64::from(voxel) * res as f64,
        };
        keys.iter()
            .map(|&key| {
                let mut b = Block {
                    tsdf: vec![0.0; res * res * res],
                    weight: vec![0; res * res * res],
                    column_integrations: vec![0; res * res],
                    near_surface: false,
                };
                // Three frames: the first observation and two averages.
                for _ in 0..3 {
                    if lanes {
                        kernel.integrate_block(&mut b, key, columns);
                    } else {
                        kernel.integrate_block_scalar(&mut b, key, columns);
                    }
                }
                (
                    b.tsdf.iter().map(|f| f.to_bits()).collect(),
                    b.weight.iter().map(|w| u32::from(*w)).collect(),
                    b.near_surface,
                )
            })
            .collect()
    }

    #[test]
    fn simd_kernel_equals_scalar() {
        // 12: not a multiple of the lanes (the scalar path through the dispatch).
        for res in [16, 8, 24, 12] {
            let scalar = run(res, false, None);
            let touched: usize = scalar
                .iter()
                .map(|(_, w, _)| w.iter().filter(|&&w| w != 0).count())
                .sum();
            let near = scalar.iter().filter(|b| b.2).count();
            // The scene reaches the kernel's every branch.
            assert!(
                touched > 1000 && near > 0,
                "res {res}: {touched} voxels, {near} near"
            );
            assert!(scalar.iter().any(|(_, w, _)| w.contains(&0)));
            assert_eq!(run(res, true, None), scalar, "res {res}");
            let mask: Vec<bool> = (0..res * res).map(|i| i % 3 != 1).collect();
            let masked = run(res, false, Some(&mask));
            assert_ne!(masked, scalar);
            assert_eq!(run(res, true, Some(&mask)), masked, "res {res}, masked");
        }
    }

    /// Weights are bytes: a voxel column integrated 255 times refuses the
    /// 256th frame, before anything changes (a wrapped weight would turn
    /// the average silently wrong).
    /// The prepared map is the definition, pixel by pixel and to the bit:
    /// `Open3D`'s float depth (0 where truncated or absent) beside the ray
    /// length's multiplier, on an image wider than tall.
    #[test]
    fn prepared_frame_is_the_per_pixel_definition() {
        let cam = PinholeCamera {
            width: 37,
            height: 23,
            fx: 30.5,
            fy: 31.25,
            cx: 17.3,
            cy: 11.9,
            distortion: Distortion::None,
        };
        let params = TsdfParams {
            voxel_m: 0.01,
            sdf_trunc_m: 0.03,
            depth_trunc_m: 1.15,
            block_resolution: 8,
            depth_sampling_stride: 1,
        };
        let raw: Vec<u16> = (0..37 * 23).map(|i| ((i * 977) % 1400) as u16).collect();
        let frame = DepthFrame {
            camera: cam,
            camera_from_base: Matrix4::identity(),
            raw: &raw,
            scale_m: 0.001,
        };
        let p = Tsdf::new(params)
            .expect("params")
            .prepare_frame(&frame)
            .expect("prepared");
        let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
        for (i, (&r, got)) in raw.iter().zip(&p.depth_mult).enumerate() {
            let (u, v) = ((i % 37) as f32, (i / 37) as f32);
            let (x, y) = ((u - cx) * (1.0 / fx), (v - cy) * (1.0 / fy));
            let d = fused_depth_m(r, 0.001, 1.15).unwrap_or(0.0);
            let m = (1.0 + x * x + y * y).sqrt();
            assert_eq!(
                (got[0].to_bits(), got[1].to_bits()),
                (d.to_bits(), m.to_bits()),
                "pixel {i}"
            );
        }
        assert_eq!(p.depth_mult.len(), raw.len());
        assert!(
            p.depth_mult.iter().any(|x| x[0] == 0.0) && p.depth_mult.iter().any(|x| x[0] > 1.0)
        );
    }

    #[test]
    fn the_256th_observation_is_refused_not_wrapped() {
        let cam = PinholeCamera {
            width: 8,
            height: 8,
            fx: 8.0,
            fy: 8.0,
            cx: 3.5,
            cy: 3.5,
            distortion: Distortion::None,
        };
        let params = TsdfParams {
            voxel_m: 0.01,
            sdf_trunc_m: 0.03,
            depth_trunc_m: 4.0,
            block_resolution: 8,
            depth_sampling_stride: 1,
        };
        let raw = vec![500u16; 64];
        let frame = DepthFrame {
            camera: cam,
            camera_from_base: Matrix4::identity(),
            raw: &raw,
            scale_m: 0.001,
        };
        let mut t = Tsdf::new(params).expect("params");
        for _ in 0..255 {
            t.integrate(&frame, None, 1).expect("within 255");
        }
        let max_weight = |t: &Tsdf| {
            t.blocks
                .iter()
                .flat_map(|b| b.weight.iter().copied())
                .max()
                .unwrap_or(0)
        };
        assert_eq!(max_weight(&t), 255);
        // The same frame each time: a voxel it observes has seen all 255
        // (no weight wrapped or carried into its neighbour's byte).
        assert!(t
            .blocks
            .iter()
            .flat_map(|b| b.weight.iter())
            .all(|w| *w == 0 || *w == 255));
        let before: Vec<Vec<u32>> = t
            .blocks
            .iter()
            .map(|b| b.tsdf.iter().map(|f| f.to_bits()).collect())
            .collect();
        let points = t.extract_points(1).len();
        assert!(points > 0);
        assert_eq!(
            t.integrate(&frame, None, 1),
            Err(TsdfError::TooManyObservations)
        );
        assert_eq!(max_weight(&t), 255);
        let after: Vec<Vec<u32>> = t
            .blocks
            .iter()
            .map(|b| b.tsdf.iter().map(|f| f.to_bits()).collect())
            .collect();
        assert_eq!(before, after, "a refused frame changes nothing");
        assert_eq!(t.extract_points(1).len(), points);
    }

    /// The lanes' pre-test drops no point and reorders none: every block's
    /// points, bit for bit and in order, as the voxel-by-voxel rule gives
    /// them, on a scene whose surface crosses block faces along every axis,
    /// with blocks whose next neighbour is absent.
    #[test]
    fn lane_extraction_equals_voxel_by_voxel() {
        for res in [8usize, 16, 32] {
            let cam = PinholeCamera {
                width: 64,
                height: 48,
                fx: 50.0,
                fy: 51.0,
                cx: 31.7,
                cy: 23.2,
                distortion: Distortion::None,
            };
            let params = TsdfParams {
                voxel_m: 1.0 / 256.0,
                sdf_trunc_m: 0.02,
                depth_trunc_m: 4.0,
                block_resolution: res,
                depth_sampling_stride: 1,
            };
            // A slanted ramp with a step and holes: the surface crosses x,
            // y and z faces; two frames from different poses.
            let raw: Vec<u16> = (0..48u16)
                .flat_map(|v| {
                    (0..64u16).map(move |u| {
                        if (u * 7 + v * 3).is_multiple_of(11) {
                            0
                        } else {
                            500 + 3 * v + u + if u > 40 { 30 } else { 0 }
                        }
                    })
                })
                .collect();
            let mut t = Tsdf::new(params).expect("params");
            for (a, dx) in [(0.07f64, 0.01), (-0.05, -0.015)] {
                let (ca, sa) = (a.cos(), a.sin());
                let camera_from_base = Matrix4::new(
                    ca, sa, 0.0, dx, //
                    sa, -ca, 0.0, 0.02, //
                    0.0, 0.0, -1.0, 0.6, //
                    0.0, 0.0, 0.0, 1.0,
                );
                let frame = DepthFrame {
                    camera: cam,
                    camera_from_base,
                    raw: &raw,
                    scale_m: 0.001,
                };
                t.integrate(&frame, None, 2).expect("integrates");
            }
            let mut total = 0;
            let mut at_open_edge = 0;
            for b in 0..t.blocks.len() {
                let (mut lanes, mut voxels) = (Vec::new(), Vec::new());
                t.extract_block_with(b, &mut lanes, true);
                t.extract_block_with(b, &mut voxels, false);
                let bits = |v: &[Point3<f64>]| -> Vec<[u64; 3]> {
                    v.iter()
                        .map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()])
                        .collect()
                };
                assert_eq!(
                    bits(&lanes),
                    bits(&voxels),
                    "res {res}, block {:?}",
                    t.keys[b]
                );
                total += voxels.len();
                let k = t.keys[b];
                let open = (0..3).any(|a| {
                    let mut n = k;
                    n[a] += 1;
                    !t.map.contains_key(&n)
                });
                if open {
                    at_open_edge += voxels.len();
                }
            }
            assert!(total > 1000, "res {res}: {total} points");
            assert!(
                at_open_edge > 0,
                "res {res}: no block with an absent neighbour has points"
            );
            assert_eq!(t.extract_points(2).len(), total);
        }
    }
}
