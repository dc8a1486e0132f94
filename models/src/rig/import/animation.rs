//! Animation clips: each glTF animation sampled at a fixed rate, with FK over the whole node
//! hierarchy (animated non-joint nodes included), giving world joint positions per frame.
//!
//! Interpolation follows the spec (§3.11): LINEAR (slerp for rotations), STEP, and CUBICSPLINE
//! (Hermite with the keyframes' in/out tangents scaled by the key interval; quaternions
//! normalised afterwards). Before the first key the first value holds, after the last the last.

use glam::{Mat4, Quat, Vec3};

use super::accessor;
use super::container::Document;
use super::error::{ImportError, lookup};
use super::scene::{Scene, unit_quat};
use super::warn::Warnings;
use crate::rig::types::{Clip, Joint, Trs};

/// Sampling settings and limits.
pub(crate) struct Sampling {
    pub fps: f32,
    pub max_frames_per_clip: usize,
    pub max_total_frames: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Path {
    Translation,
    Rotation,
    Scale,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Interp {
    Linear,
    Step,
    Cubic,
}

/// One decoded channel.
pub(crate) struct Channel {
    node: usize,
    path: Path,
    interp: Interp,
    times: Vec<f32>,
    /// Flat values: `ncomp` per key (×3 for CUBICSPLINE: in-tangent, value, out-tangent).
    values: Vec<f32>,
}

impl Channel {
    fn ncomp(&self) -> usize {
        if self.path == Path::Rotation { 4 } else { 3 }
    }

    /// The keyframe value (not tangent) of key `k`.
    fn key(&self, k: usize) -> &[f32] {
        let n = self.ncomp();
        let at = if self.interp == Interp::Cubic {
            (3 * k + 1) * n
        } else {
            k * n
        };
        &self.values[at..at + n]
    }

    /// The value at time `t`, as 3 or 4 components in `out`.
    fn sample(&self, t: f32, out: &mut [f32; 4]) {
        let n = self.ncomp();
        let last = self.times.len() - 1;
        let k = self.times.partition_point(|&x| x <= t);
        let (i, j) = match k {
            0 => (0, 0),
            k if k > last => (last, last),
            k => (k - 1, k),
        };
        let (t0, t1) = (self.times[i], self.times[j]);
        let td = t1 - t0;
        if i == j || td <= 0.0 {
            out[..n].copy_from_slice(self.key(j));
            return;
        }
        let u = ((t - t0) / td).clamp(0.0, 1.0);
        match self.interp {
            Interp::Step => out[..n].copy_from_slice(self.key(i)),
            Interp::Linear if self.path == Path::Rotation => {
                let a = Quat::from_slice(self.key(i));
                let b = Quat::from_slice(self.key(j));
                out.copy_from_slice(&a.slerp(b, u).normalize().to_array());
            }
            Interp::Linear => {
                let (a, b) = (self.key(i), self.key(j));
                for ((o, x), y) in out.iter_mut().zip(a).zip(b) {
                    *o = x * (1.0 - u) + y * u;
                }
            }
            Interp::Cubic => {
                let (u2, u3) = (u * u, u * u * u);
                let h00 = 2.0 * u3 - 3.0 * u2 + 1.0;
                let h10 = u3 - 2.0 * u2 + u;
                let h01 = -2.0 * u3 + 3.0 * u2;
                let h11 = u3 - u2;
                let out_tan = &self.values[(3 * i + 2) * n..(3 * i + 3) * n];
                let in_tan = &self.values[(3 * j) * n..(3 * j + 1) * n];
                let (a, b) = (self.key(i), self.key(j));
                for (c, o) in out.iter_mut().take(n).enumerate() {
                    *o = h00 * a[c] + h10 * td * out_tan[c] + h01 * b[c] + h11 * td * in_tan[c];
                }
                if n == 4 {
                    let q = Quat::from_slice(&out[..]);
                    out.copy_from_slice(&unit_quat(q).unwrap_or(Quat::IDENTITY).to_array());
                }
            }
        }
    }
}

fn anim_err(animation: usize, channel: usize, reason: impl Into<String>) -> ImportError {
    ImportError::Animation {
        animation,
        channel,
        reason: reason.into(),
    }
}

/// Decodes and checks one channel. `Ok(None)` for channels the rig ignores (morph weights,
/// channels without a node, unknown paths), with the reason.
fn decode_channel(
    doc: &Document,
    ai: usize,
    ci: usize,
    node_count: usize,
) -> Result<Result<Channel, &'static str>, ImportError> {
    let anim = &doc.root.animations[ai];
    let ch = &anim.channels[ci];
    let path = match ch.target.path.as_str() {
        "translation" => Path::Translation,
        "rotation" => Path::Rotation,
        "scale" => Path::Scale,
        "weights" => return Ok(Err("weights")),
        _ => return Ok(Err("path")),
    };
    let Some(node) = ch.target.node else {
        return Ok(Err("no node"));
    };
    if node >= node_count {
        return Err(ImportError::BadReference {
            what: format!("animation {ai} channel {ci} target"),
            kind: "node",
            index: node,
            len: node_count,
        });
    }
    let sampler = lookup(&anim.samplers, ch.sampler, "sampler", || {
        format!("animation {ai} channel {ci}")
    })?;
    let interp = match sampler.interpolation.as_deref() {
        None | Some("LINEAR") => Interp::Linear,
        Some("STEP") => Interp::Step,
        Some("CUBICSPLINE") => Interp::Cubic,
        Some(other) => return Err(anim_err(ai, ci, format!("unknown interpolation {other:?}"))),
    };
    let what = format!("animation {ai} sampler {} input", ch.sampler);
    let tv = accessor::read(doc, sampler.input, &what)?;
    accessor::expect(&tv, sampler.input, &what, &[1], &[accessor::F32], false)?;
    let times: Vec<f32> = tv.data.iter().map(|&x| x as f32).collect();
    if times.is_empty() {
        return Err(anim_err(ai, ci, "the sampler has no keyframes"));
    }
    if let Some(k) = times.iter().position(|t| !t.is_finite()) {
        return Err(ImportError::NonFinite(format!(
            "animation {ai} channel {ci} keyframe time {k}"
        )));
    }
    if let Some(k) = times.windows(2).position(|w| w[1] < w[0]) {
        return Err(anim_err(
            ai,
            ci,
            format!(
                "keyframe times decrease at key {} ({} after {})",
                k + 1,
                times[k + 1],
                times[k]
            ),
        ));
    }
    let ncomp = if path == Path::Rotation { 4 } else { 3 };
    let what = format!("animation {ai} sampler {} output", ch.sampler);
    let mut values = accessor::read_f32(doc, sampler.output, &what, ncomp)?;
    let per_key = if interp == Interp::Cubic { 3 } else { 1 };
    if values.len() != times.len() * per_key * ncomp {
        return Err(anim_err(
            ai,
            ci,
            format!(
                "{} output values for {} keyframes ({:?} needs {})",
                values.len() / ncomp,
                times.len(),
                interp,
                times.len() * per_key
            ),
        ));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(ImportError::NonFinite(format!(
            "animation {ai} channel {ci} output values"
        )));
    }
    if path == Path::Rotation && interp != Interp::Cubic {
        for (k, q) in values.chunks_exact_mut(4).enumerate() {
            let u = unit_quat(Quat::from_slice(q)).ok_or_else(|| {
                ImportError::Degenerate(format!(
                    "animation {ai} channel {ci} keyframe {k}: rotation has zero length"
                ))
            })?;
            q.copy_from_slice(&u.to_array());
        }
    }
    Ok(Ok(Channel {
        node,
        path,
        interp,
        times,
        values,
    }))
}

/// Samples every animation of the file. Clips that drive no node transform are skipped.
pub(crate) fn sample_clips(
    doc: &Document,
    scene: &Scene,
    joints: &[Joint],
    sampling: &Sampling,
    warnings: &mut Warnings,
) -> Result<Vec<Clip>, ImportError> {
    let n = scene.parent.len();
    // FK only needs the joints and their ancestors.
    let mut needed = vec![false; n];
    for j in joints {
        let mut a = Some(j.node);
        while let Some(x) = a {
            if needed[x] {
                break;
            }
            needed[x] = true;
            a = scene.parent[x];
        }
    }
    let order: Vec<usize> = scene.order.iter().copied().filter(|&i| needed[i]).collect();
    let mut clips = Vec::new();
    let mut total_frames = 0usize;
    let mut skipped: Vec<String> = Vec::new();
    let mut morph_clips = 0usize;
    let mut dropped = Vec::new();
    let mut truncated = Vec::new();
    let mut world = vec![Mat4::IDENTITY; n];
    for ai in 0..doc.root.animations.len() {
        let anim = &doc.root.animations[ai];
        let mut chans: Vec<Channel> = Vec::new();
        let mut had_weights = false;
        for ci in 0..anim.channels.len() {
            match decode_channel(doc, ai, ci, n)? {
                Ok(c) => {
                    // A later channel on the same property replaces an earlier one.
                    chans.retain(|o| !(o.node == c.node && o.path == c.path));
                    chans.push(c);
                }
                Err("weights") => had_weights = true,
                Err(why) => skipped.push(format!("animation {ai} channel {ci} ({why})")),
            }
        }
        morph_clips += usize::from(had_weights);
        let name = anim
            .name
            .clone()
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| format!("clip_{ai}"));
        chans.retain(|c| needed[c.node]);
        if chans.is_empty() {
            skipped.push(format!("animation {ai} {name:?} (moves no joint)"));
            continue;
        }
        for c in &chans {
            if scene.local_trs[c.node].is_none() {
                return Err(ImportError::Degenerate(format!(
                    "node {} is animated but its matrix does not decompose into TRS",
                    c.node
                )));
            }
        }
        let duration = chans
            .iter()
            .filter_map(|c| c.times.last().copied())
            .fold(0.0f32, f32::max)
            .max(0.0);
        // `as` saturates for huge (finite) times; the cap below then applies.
        let want = ((f64::from(duration) * f64::from(sampling.fps) + 1e-4).floor() as u64)
            .saturating_add(1);
        let mut frames_n = usize::try_from(want).unwrap_or(usize::MAX);
        if frames_n > sampling.max_frames_per_clip {
            truncated.push(format!(
                "{name:?} ({frames_n} → {})",
                sampling.max_frames_per_clip
            ));
            frames_n = sampling.max_frames_per_clip;
        }
        if total_frames + frames_n > sampling.max_total_frames {
            dropped.push(name);
            continue;
        }
        total_frames += frames_n;
        // Per animated node, its index in `anim_trs`.
        let mut slot = vec![usize::MAX; n];
        let mut anim_nodes: Vec<usize> = Vec::new();
        for c in &chans {
            if slot[c.node] == usize::MAX {
                slot[c.node] = anim_nodes.len();
                anim_nodes.push(c.node);
            }
        }
        let mut trs: Vec<Trs> = anim_nodes
            .iter()
            .map(|&x| scene.local_trs[x].unwrap_or(Trs::IDENTITY))
            .collect();
        let mut frames = Vec::with_capacity(frames_n);
        let mut v = [0f32; 4];
        for f in 0..frames_n {
            let t = f as f32 / sampling.fps;
            for c in &chans {
                c.sample(t, &mut v);
                let s = &mut trs[slot[c.node]];
                match c.path {
                    Path::Translation => s.translation = Vec3::from_slice(&v),
                    Path::Rotation => s.rotation = Quat::from_array(v),
                    Path::Scale => s.scale = Vec3::from_slice(&v),
                }
            }
            for &x in &order {
                let local = if slot[x] == usize::MAX {
                    scene.local[x]
                } else {
                    trs[slot[x]].matrix()
                };
                world[x] = match scene.parent[x] {
                    Some(p) => world[p] * local,
                    None => local,
                };
            }
            let pos: Vec<Vec3> = joints
                .iter()
                .map(|j| world[j.node].w_axis.truncate())
                .collect();
            if let Some(j) = pos.iter().position(|p| !p.is_finite()) {
                return Err(ImportError::NonFinite(format!(
                    "animation {ai} frame {f}: world position of node {}",
                    joints[j].node
                )));
            }
            frames.push(pos);
        }
        clips.push(Clip {
            name,
            fps: sampling.fps,
            frames,
        });
    }
    if morph_clips > 0 {
        warnings.push(
            "morph_channels_skipped",
            format!(
                "{morph_clips} animation(s) drive morph-target weights; those channels are skipped"
            ),
        );
    }
    if !skipped.is_empty() {
        warnings.push(
            "channels_skipped",
            format!("ignored: {}", skipped.join(", ")),
        );
    }
    if !truncated.is_empty() {
        warnings.push(
            "clip_truncated",
            format!("clips cut to max_frames_per_clip: {}", truncated.join(", ")),
        );
    }
    if !dropped.is_empty() {
        warnings.push(
            "clips_dropped",
            format!(
                "the total frame limit ({}) was reached; clips not sampled: {dropped:?}",
                sampling.max_total_frames
            ),
        );
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chan(path: Path, interp: Interp, times: Vec<f32>, values: Vec<f32>) -> Channel {
        Channel {
            node: 0,
            path,
            interp,
            times,
            values,
        }
    }

    #[test]
    fn linear_step_and_clamping() {
        let c = chan(
            Path::Translation,
            Interp::Linear,
            vec![1.0, 3.0],
            vec![0., 0., 0., 2., 4., 6.],
        );
        let mut v = [0.0; 4];
        c.sample(2.0, &mut v);
        assert_eq!(&v[..3], &[1.0, 2.0, 3.0]);
        c.sample(0.0, &mut v);
        assert_eq!(&v[..3], &[0.0, 0.0, 0.0]);
        c.sample(9.0, &mut v);
        assert_eq!(&v[..3], &[2.0, 4.0, 6.0]);
        let s = chan(
            Path::Translation,
            Interp::Step,
            vec![1.0, 3.0],
            vec![0., 0., 0., 2., 4., 6.],
        );
        s.sample(2.9, &mut v);
        assert_eq!(&v[..3], &[0.0, 0.0, 0.0]);
        s.sample(3.0, &mut v);
        assert_eq!(&v[..3], &[2.0, 4.0, 6.0]);
    }

    #[test]
    fn linear_rotation_is_slerp_on_the_short_arc() {
        let a = Quat::IDENTITY;
        let b = -Quat::from_rotation_y(std::f32::consts::FRAC_PI_2); // same rotation, far sign
        let mut vals = a.to_array().to_vec();
        vals.extend(b.to_array());
        let c = chan(Path::Rotation, Interp::Linear, vec![0.0, 1.0], vals);
        let mut v = [0.0; 4];
        c.sample(0.5, &mut v);
        let q = Quat::from_array(v);
        let want = Quat::from_rotation_y(std::f32::consts::FRAC_PI_4);
        assert!(q.dot(want).abs() > 0.9999, "{q:?}");
    }

    #[test]
    fn cubic_spline_is_hermite() {
        // Scalar-like test on x: p0 = 0, p1 = 1, out-tangent of key 0 = 2, in-tangent of key 1 = 0,
        // over td = 2. At u = 0.5: h00=0.5 h10=0.125 h01=0.5 h11=-0.125 → 0.5 + 0.125·2·2 = 1.0.
        let vals = vec![
            0., 0., 0., /* in0 */ 0., 0., 0., /* v0 */ 2., 0., 0., /* out0 */
            0., 0., 0., /* in1 */ 1., 0., 0., /* v1 */ 0., 0., 0., /* out1 */
        ];
        let c = chan(Path::Translation, Interp::Cubic, vec![0.0, 2.0], vals);
        let mut v = [0.0; 4];
        c.sample(1.0, &mut v);
        assert!((v[0] - 1.0).abs() < 1e-6, "{v:?}");
        c.sample(2.0, &mut v);
        assert!((v[0] - 1.0).abs() < 1e-6);
        c.sample(0.0, &mut v);
        assert!(v[0].abs() < 1e-6);
    }

    #[test]
    fn equal_times_take_the_later_key() {
        let c = chan(
            Path::Scale,
            Interp::Linear,
            vec![0.0, 1.0, 1.0],
            vec![1., 1., 1., 2., 2., 2., 3., 3., 3.],
        );
        let mut v = [0.0; 4];
        c.sample(1.0, &mut v);
        assert_eq!(&v[..3], &[3.0, 3.0, 3.0]);
    }
}
