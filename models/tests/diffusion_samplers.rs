//! Samplers, inversion, guidance, interpolation and the step engine, on small random-weight
//! denoisers (random weights exercise the sampler math; they are not the product model).

mod net_common;

use std::sync::Arc;

use candle_core::Device;
use models::diffusion::{
    self, BoneTerm, GradientPath, Guidance, Handle, Job, JobKind, JobSpec, Move, Sampler, Schedule,
    step_jobs,
};
use models::net::{Denoiser, PreparedRig, weights};
use net_common::{max_abs_diff, random_rig, rms, small_config};

fn model(seed: u64) -> Denoiser {
    weights::random_model(&small_config(), seed, &Device::Cpu).unwrap()
}

fn rig(m: &Denoiser, n: usize, seed: u64) -> Arc<PreparedRig> {
    Arc::new(
        m.prepare(&random_rig(n, m.config().feature_dim, seed))
            .unwrap(),
    )
}

#[test]
fn cosine_schedule_and_plans() {
    let s = Schedule::cosine(100).unwrap();
    let a = s.alphas_cumprod();
    assert_eq!(a.len(), 100);
    assert!(a.windows(2).all(|w| w[1] < w[0]), "ᾱ decreases");
    assert!(
        a[0] > 0.999 && a[99] < 1e-3,
        "ᾱ_0 = {}, ᾱ_99 = {}",
        a[0],
        a[99]
    );
    assert_eq!(s.plan(100).unwrap(), (0..100).rev().collect::<Vec<_>>());
    let p25 = s.plan(25).unwrap();
    assert_eq!((p25.len(), p25[0], p25[24]), (25, 99, 3));
    assert_eq!(s.plan(1).unwrap(), vec![99]);
    assert!(s.plan(0).is_err() && s.plan(101).is_err());
    assert!(Schedule::cosine(1).is_err());
    assert!(s.alpha_bar(Some(100)).is_err());
    assert_eq!(s.alpha_bar(None).unwrap(), 1.0);
}

#[test]
fn shifted_plans_keep_their_length_and_move_steps_to_the_clean_end() {
    let s = Schedule::cosine(100).unwrap();
    for steps in 1..=100 {
        assert_eq!(
            s.plan_shifted(steps, 1.0).unwrap(),
            s.plan(steps).unwrap(),
            "shift 1 is the even plan ({steps} steps)"
        );
        for shift in [0.1, 0.4, 0.6, 2.0, 10.0] {
            let p = s.plan_shifted(steps, shift).unwrap();
            assert_eq!(p.len(), steps, "shift {shift}, {steps} steps");
            assert_eq!(p[0], 99, "every plan starts at pure noise");
            assert!(
                p.windows(2).all(|w| w[1] < w[0]),
                "strictly descending: shift {shift}, {steps} steps: {p:?}"
            );
        }
    }
    assert_eq!(
        s.plan_shifted(100, 0.1).unwrap(),
        (0..100).rev().collect::<Vec<_>>(),
        "T steps visit every level whatever the shift"
    );
    // Shift 0.4 (the shipped default): finer steps at low noise, coarser at high noise.
    let even = s.plan(25).unwrap();
    let shifted = s.plan_shifted(25, 0.4).unwrap();
    let low = |p: &[usize]| p.iter().filter(|&&t| t < 20).count();
    assert!(
        low(&shifted) > low(&even) && shifted[24] < even[24] && shifted[1] < even[1],
        "even {even:?} vs shifted {shifted:?}"
    );
    let late = s.plan_shifted(25, 2.0).unwrap();
    assert!(
        low(&late) < low(&even),
        "shift 2 moves steps to high noise: {late:?}"
    );
    for bad in [0.0, 0.05, 11.0, f32::NAN, f32::INFINITY, -1.0] {
        let e = s.plan_shifted(25, bad).unwrap_err().to_string();
        assert!(e.contains("plan_shift"), "{bad}: {e}");
    }
    assert!(s.plan_shifted(0, 0.4).is_err() && s.plan_shifted(101, 0.4).is_err());
}

#[test]
fn ddpm_move_is_the_ddpm_posterior() {
    let s = Schedule::cosine(100).unwrap();
    for t in [1usize, 10, 50, 98, 99] {
        let c = Move::Denoise {
            t,
            to: Some(t - 1),
            eta: 1.0,
        }
        .coeffs(&s)
        .unwrap();
        let (ab, abp, beta) = (
            s.alphas_cumprod()[t],
            s.alphas_cumprod()[t - 1],
            s.betas()[t],
        );
        let c0 = abp.sqrt() * beta / (1.0 - ab);
        let ct = (1.0 - beta).sqrt() * (1.0 - abp) / (1.0 - ab);
        let var = (1.0 - abp) / (1.0 - ab) * beta;
        assert!(
            (f64::from(c.x0) - c0).abs() < 1e-5,
            "t={t}: x0 coeff {} vs {c0}",
            c.x0
        );
        assert!(
            (f64::from(c.x) - ct).abs() < 1e-5,
            "t={t}: x coeff {} vs {ct}",
            c.x
        );
        assert!(
            (f64::from(c.noise).powi(2) - var).abs() < 1e-6,
            "t={t}: variance"
        );
    }
    // The last DDPM step returns the prediction itself.
    let last = Move::Denoise {
        t: 0,
        to: None,
        eta: 1.0,
    }
    .coeffs(&s)
    .unwrap();
    assert!((last.x0 - 1.0).abs() < 1e-6 && last.x.abs() < 1e-6 && last.noise.abs() < 1e-6);
    // DDIM η = 0 is deterministic.
    let d = Move::Denoise {
        t: 99,
        to: Some(95),
        eta: 0.0,
    }
    .coeffs(&s)
    .unwrap();
    assert_eq!(d.noise, 0.0);
}

#[test]
fn sampling_is_seeded_and_reproducible() {
    let m = model(1);
    let r = rig(&m, 9, 2);
    for sampler in [
        Sampler::Ddpm,
        Sampler::Ddim {
            steps: 10,
            eta: 0.5,
            shift: 1.0,
        },
    ] {
        let a = diffusion::sample(&m, &r, 3, sampler, 7).unwrap();
        let b = diffusion::sample(&m, &r, 3, sampler, 7).unwrap();
        let c = diffusion::sample(&m, &r, 3, sampler, 8).unwrap();
        assert_eq!(a.len(), 3 * 9 * 3);
        assert!(a.iter().all(|v| v.is_finite()));
        assert_eq!(a, b, "{sampler:?}: same seed → bit-identical");
        assert!(
            max_abs_diff(&a, &c) > 1e-3,
            "{sampler:?}: another seed differs"
        );
        // Rows are different draws.
        assert!(max_abs_diff(&a[..27], &a[27..54]) > 1e-3);
    }
}

#[test]
fn per_row_timesteps_in_one_batch_match_separate_runs() {
    let m = model(3);
    let r1 = rig(&m, 6, 4);
    let r2 = rig(&m, 13, 5);
    let s = m.schedule().clone();
    let specs = [
        (
            r1.clone(),
            JobSpec {
                kind: JobKind::Sample(Sampler::Ddpm),
                rows: 2,
                seed: 1,
                start: None,
            },
        ),
        (
            r2.clone(),
            JobSpec {
                kind: JobKind::Sample(Sampler::Ddim {
                    steps: 7,
                    eta: 1.0,
                    shift: 1.0,
                }),
                rows: 3,
                seed: 2,
                start: None,
            },
        ),
        (
            r1.clone(),
            JobSpec {
                kind: JobKind::Sample(Sampler::Ddim {
                    steps: 30,
                    eta: 0.0,
                    shift: 1.0,
                }),
                rows: 1,
                seed: 3,
                start: None,
            },
        ),
    ];
    let mut together: Vec<Job> = specs
        .iter()
        .map(|(r, sp)| Job::new(r.clone(), sp.clone(), &s).unwrap())
        .collect();
    // Start the third job late, as continuous batching would.
    let mut steps = 0;
    while together.iter().any(|j| !j.is_done()) {
        let mut refs: Vec<&mut Job> = together
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| *i != 2 || steps >= 5)
            .map(|(_, j)| j)
            .collect();
        step_jobs(&m, &s, &mut refs).unwrap();
        steps += 1;
    }
    for (k, (r, sp)) in specs.iter().enumerate() {
        let mut alone = Job::new(r.clone(), sp.clone(), &s).unwrap();
        diffusion::run_to_completion(&m, &mut [&mut alone]).unwrap();
        let d = max_abs_diff(alone.output().unwrap(), together[k].output().unwrap());
        assert!(d < 1e-4, "job {k}: batched vs alone differ by {d}");
    }
}

#[test]
fn ddim_inversion_round_trips() {
    let m = model(6);
    let r = rig(&m, 10, 7);
    let steps = 50;
    // Poses from the model itself (those are what re-sampling can reach).
    let z: Vec<f32> = {
        let job = Job::new(
            r.clone(),
            JobSpec {
                kind: JobKind::Sample(Sampler::Ddpm),
                rows: 4,
                seed: 9,
                start: None,
            },
            m.schedule(),
        )
        .unwrap();
        job.state().to_vec()
    };
    let x0 = diffusion::decode(&m, &r, z.clone(), 4, steps).unwrap();
    let zi = diffusion::invert(&m, &r, x0.clone(), 4, steps).unwrap();
    let x0r = diffusion::decode(&m, &r, zi.clone(), 4, steps).unwrap();
    let err = rms(&x0.iter().zip(&x0r).map(|(a, b)| a - b).collect::<Vec<_>>());
    // Scale: how far apart two different poses of this model are.
    let spread = rms(&x0[..30]
        .iter()
        .zip(&x0[30..60])
        .map(|(a, b)| a - b)
        .collect::<Vec<_>>());
    eprintln!("round trip: err {err}, spread {spread}");
    assert!(spread > 0.05, "samples do not differ (spread {spread})");
    assert!(
        err < 0.05 * spread,
        "round-trip error {err} vs sample spread {spread}"
    );
    // The inverted noise is close to the original noise too.
    let zerr = rms(&z.iter().zip(&zi).map(|(a, b)| a - b).collect::<Vec<_>>());
    assert!(zerr < 0.2, "noise error {zerr}");
    // A wrong inversion (one step) does much worse: the check can fail.
    let z1 = diffusion::invert(&m, &r, x0.clone(), 4, 1).unwrap();
    let x1 = diffusion::decode(&m, &r, z1, 4, steps).unwrap();
    let err1 = rms(&x0.iter().zip(&x1).map(|(a, b)| a - b).collect::<Vec<_>>());
    eprintln!("noise err {zerr}, 1-step err {err1}");
    assert!(
        err1 > 2.0 * err,
        "1-step inversion {err1} vs {steps}-step {err}"
    );
}

fn handles() -> Guidance {
    Guidance {
        handles: vec![
            Handle {
                node: 3,
                target: [1.5, 0.5, -1.0],
                weight: 1.0,
            },
            Handle {
                node: 7,
                target: [-1.0, 1.0, 0.5],
                weight: 1.0,
            },
        ],
        bones: None,
        scale: 1.0,
        max_ratio: 2.0,
        impute: false,
        last_moves: None,
        gradient: GradientPath::Network,
    }
}

#[test]
fn guidance_reduces_the_handle_energy() {
    let m = model(8);
    let r = rig(&m, 10, 9);
    let g = handles();
    let sampler = Sampler::Ddim {
        steps: 20,
        eta: 0.0,
        shift: 1.0,
    };
    let free = diffusion::sample(&m, &r, 4, sampler, 3).unwrap();
    let guided = diffusion::guided(&m, &r, 4, sampler, g.clone(), 3, None).unwrap();
    let energy =
        |x: &[f32]| -> f32 { x.chunks(30).map(|p| g.energy(p, r.rest())).sum::<f32>() / 4.0 };
    let (ef, eg) = (energy(&free), energy(&guided));
    eprintln!("energy guided {eg} unguided {ef}");
    assert!(eg < 0.5 * ef, "guided energy {eg} vs unguided {ef}");
    // Zero scale is the unguided sampler exactly (same seed, same rows).
    let mut zero = g.clone();
    zero.scale = 0.0;
    let same = diffusion::guided(&m, &r, 4, sampler, zero, 3, None).unwrap();
    assert!(max_abs_diff(&same, &free) < 1e-5);
}

#[test]
fn last_moves_limits_guidance_to_the_end_of_the_plan() {
    let m = model(8);
    let r = rig(&m, 10, 9);
    let sampler = Sampler::Ddim {
        steps: 12,
        eta: 0.0,
        shift: 1.0,
    };
    let run = |last_moves: Option<usize>| {
        let mut g = handles();
        g.last_moves = last_moves;
        diffusion::guided(&m, &r, 3, sampler, g, 5, None).unwrap()
    };
    let free = diffusion::sample(&m, &r, 3, sampler, 5).unwrap();
    // No guided move is the plain sampler; every move is the same as no limit.
    assert!(max_abs_diff(&run(Some(0)), &free) < 1e-5);
    assert!(max_abs_diff(&run(Some(12)), &run(None)) < 1e-6);
    // Guiding only the last moves changes the result, but less than guiding all of them.
    let (late, all) = (run(Some(2)), run(None));
    let (d_late, d_all) = (max_abs_diff(&late, &free), max_abs_diff(&all, &free));
    assert!(
        d_late > 1e-4,
        "the last two moves were not guided ({d_late})"
    );
    assert!(d_late < d_all, "late {d_late} vs all {d_all}");
}

#[test]
fn bone_length_guidance_keeps_the_rest_bones() {
    let m = model(8);
    let r = rig(&m, 10, 9);
    let sigma_p = 0.5;
    let g = Guidance::bone_lengths(r.rest(), r.parents(), sigma_p, 1.0)
        .unwrap()
        .expect("the test rig has bones");
    let pairs = &g.bones.as_ref().unwrap().pairs;
    assert_eq!(pairs.len(), r.parents().iter().flatten().count());
    assert_eq!(g.last_moves, Some(diffusion::BONE_GUIDANCE_MOVES));
    assert_eq!(g.gradient, GradientPath::Input);
    assert!(g.handles.is_empty());
    // Off, and out of range.
    assert!(
        Guidance::bone_lengths(r.rest(), r.parents(), sigma_p, 0.0)
            .unwrap()
            .is_none()
    );
    for bad in [-1.0, f32::NAN, diffusion::MAX_BONE_GUIDANCE + 1.0] {
        let e = Guidance::bone_lengths(r.rest(), r.parents(), sigma_p, bad).unwrap_err();
        assert!(e.to_string().contains("bone_guidance"), "{e}");
    }
}

#[test]
fn the_input_path_projects_bones_and_refuses_handles() {
    let m = model(8);
    let r = rig(&m, 10, 9);
    let sigma_p = 0.5;
    let g = Guidance::bone_lengths(r.rest(), r.parents(), sigma_p, 1.0)
        .unwrap()
        .unwrap();
    let bones = g.bones.as_ref().unwrap();
    // The rest pose keeps its bones: nothing to move.
    let still = bones.projection(&[0.0; 30], r.rest(), 1.0);
    assert!(still.iter().all(|v| v.abs() < 1e-6), "{still:?}");
    // A stretched pose comes most of the way back; strength 0 leaves it.
    let x: Vec<f32> = (0..30)
        .map(|i| 0.05 * ((i * 7 % 11) as f32 - 5.0))
        .collect();
    let moved: Vec<f32> = x
        .iter()
        .zip(bones.projection(&x, r.rest(), 1.0))
        .map(|(a, d)| a + d)
        .collect();
    let (before, after) = (g.energy(&x, r.rest()), g.energy(&moved, r.rest()));
    assert!(after < 0.1 * before, "energy {before} → {after}");
    let none = bones.projection(&x, r.rest(), 0.0);
    assert!(none.iter().all(|v| *v == 0.0));
    // The sampled poses change, reproducibly, and only in the guided moves.
    let sampler = Sampler::Ddim {
        steps: 10,
        eta: 0.0,
        shift: 1.0,
    };
    let free = diffusion::sample(&m, &r, 3, sampler, 4).unwrap();
    let a = diffusion::guided(&m, &r, 3, sampler, g.clone(), 4, None).unwrap();
    let b = diffusion::guided(&m, &r, 3, sampler, g.clone(), 4, None).unwrap();
    assert_eq!(a, b);
    assert!(max_abs_diff(&a, &free) > 1e-5);
    // Handles need the network's gradient.
    let mut with_handles = handles();
    with_handles.gradient = GradientPath::Input;
    let e = diffusion::guided(&m, &r, 1, sampler, with_handles, 4, None).unwrap_err();
    assert!(e.to_string().contains("guidance.gradient"), "{e}");
}

#[test]
fn imputation_puts_the_handles_on_their_targets() {
    let m = model(8);
    let r = rig(&m, 10, 9);
    let mut g = handles();
    g.impute = true;
    let sampler = Sampler::Ddim {
        steps: 10,
        eta: 0.0,
        shift: 1.0,
    };
    let out = diffusion::guided(&m, &r, 3, sampler, g.clone(), 4, None).unwrap();
    let free = diffusion::sample(&m, &r, 3, sampler, 4).unwrap();
    for (row, pose) in out.chunks(30).enumerate() {
        for h in &g.handles {
            for k in 0..3 {
                let v = pose[h.node * 3 + k];
                assert!(
                    (v - h.target[k]).abs() < 1e-5,
                    "row {row} node {}: {v}",
                    h.node
                );
            }
        }
    }
    // The other nodes are the network's, not the unguided sample's.
    assert!(max_abs_diff(&out, &free) > 1e-3);
}

#[test]
fn bone_term_and_guided_jobs_batch_with_others() {
    let m = model(10);
    let r = rig(&m, 10, 11);
    let parents = r.parents().to_vec();
    let pairs: Vec<(usize, usize)> = parents
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    let mut g = handles();
    g.bones = Some(BoneTerm {
        pairs,
        weight: 1.0,
        sigma_p: 0.1,
    });
    let s = m.schedule().clone();
    let sampler = Sampler::Ddim {
        steps: 10,
        eta: 0.0,
        shift: 1.0,
    };
    let guided = JobSpec {
        kind: JobKind::Guided {
            sampler,
            guidance: g.clone(),
        },
        rows: 2,
        seed: 5,
        start: None,
    };
    let plain = JobSpec {
        kind: JobKind::Sample(Sampler::Ddpm),
        rows: 1,
        seed: 6,
        start: None,
    };
    let other = rig(&m, 4, 12);
    let mut a = Job::new(r.clone(), guided.clone(), &s).unwrap();
    let mut b = Job::new(other.clone(), plain.clone(), &s).unwrap();
    diffusion::run_to_completion(&m, &mut [&mut a, &mut b]).unwrap();
    let mut a1 = Job::new(r.clone(), guided, &s).unwrap();
    diffusion::run_to_completion(&m, &mut [&mut a1]).unwrap();
    let mut b1 = Job::new(other, plain, &s).unwrap();
    diffusion::run_to_completion(&m, &mut [&mut b1]).unwrap();
    assert!(max_abs_diff(a.output().unwrap(), a1.output().unwrap()) < 1e-4);
    assert!(max_abs_diff(b.output().unwrap(), b1.output().unwrap()) < 1e-4);
    let e = g.energy(&a.output().unwrap()[..30], r.rest());
    assert!(e.is_finite());
}

#[test]
fn interpolation_passes_through_both_ends() {
    let m = model(12);
    let r = rig(&m, 8, 13);
    let steps = 40;
    let z = Job::new(
        r.clone(),
        JobSpec {
            kind: JobKind::Sample(Sampler::Ddpm),
            rows: 2,
            seed: 4,
            start: None,
        },
        m.schedule(),
    )
    .unwrap()
    .state()
    .to_vec();
    let ends = diffusion::decode(&m, &r, z, 2, steps).unwrap();
    let (a, b) = ends.split_at(24);
    let path = diffusion::interpolate(&m, &r, a, b, &[0.0, 0.5, 1.0], steps).unwrap();
    let spread = rms(&a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>());
    let d = |p: &[f32], q: &[f32]| rms(&p.iter().zip(q).map(|(x, y)| x - y).collect::<Vec<_>>());
    assert!(
        d(&path[..24], a) < 0.1 * spread,
        "start {} vs spread {spread}",
        d(&path[..24], a)
    );
    assert!(d(&path[48..], b) < 0.1 * spread, "end");
    let mid = &path[24..48];
    assert!(
        d(mid, a) > 0.1 * spread && d(mid, b) > 0.1 * spread,
        "the middle is new"
    );
    // slerp keeps the norm of equal-norm noises.
    let u = vec![1.0f32, 0.0, 0.0];
    let v = vec![0.0f32, 1.0, 0.0];
    let w = diffusion::slerp(&u, &v, 0.5);
    assert!((rms(&w) * 3f32.sqrt() - 1.0).abs() < 1e-6);
}

#[test]
fn jobs_reject_bad_specs() {
    let m = model(14);
    let r = rig(&m, 5, 15);
    let s = m.schedule().clone();
    let spec = |kind, rows, start| JobSpec {
        kind,
        rows,
        seed: 0,
        start,
    };
    let err = |sp: JobSpec| Job::new(r.clone(), sp, &s).unwrap_err().to_string();
    assert!(err(spec(JobKind::Sample(Sampler::Ddpm), 0, None)).contains("rows"));
    assert!(
        err(spec(
            JobKind::Sample(Sampler::Ddim {
                steps: 0,
                eta: 0.0,
                shift: 1.0
            }),
            1,
            None
        ))
        .contains("steps")
    );
    assert!(
        err(spec(
            JobKind::Sample(Sampler::Ddim {
                steps: 5,
                eta: 2.0,
                shift: 1.0
            }),
            1,
            None
        ))
        .contains("eta")
    );
    assert!(err(spec(JobKind::Invert { steps: 5 }, 1, None)).contains("start"));
    assert!(err(spec(JobKind::Sample(Sampler::Ddpm), 1, Some(vec![0.0; 14]))).contains("start"));
    let mut g = handles();
    g.handles[0].node = 5;
    let e = err(spec(
        JobKind::Guided {
            sampler: Sampler::Ddpm,
            guidance: g,
        },
        1,
        None,
    ));
    assert!(e.contains("node 5"), "{e}");
    let mut g = handles();
    g.handles[1].node = 2;
    g.max_ratio = 0.0;
    assert!(
        err(spec(
            JobKind::Guided {
                sampler: Sampler::Ddpm,
                guidance: g
            },
            1,
            None
        ))
        .contains("max_ratio")
    );
    // The wrong schedule is refused.
    let mut job = Job::new(r.clone(), spec(JobKind::Sample(Sampler::Ddpm), 1, None), &s).unwrap();
    let other = Schedule::cosine(50).unwrap();
    assert!(step_jobs(&m, &other, &mut [&mut job]).is_err());
}

#[test]
fn large_batches_are_sliced_without_changing_results() {
    // 50 rows × 50 nodes = 2500 tokens > FORWARD_TOKENS: the engine runs two slices.
    let m = model(16);
    let r = rig(&m, 50, 17);
    let rows = 50;
    assert!(rows * 50 > diffusion::engine::FORWARD_TOKENS);
    let spec = JobSpec {
        kind: JobKind::Sample(Sampler::Ddim {
            steps: 1,
            eta: 0.0,
            shift: 1.0,
        }),
        rows,
        seed: 3,
        start: None,
    };
    let mut job = Job::new(r.clone(), spec, m.schedule()).unwrap();
    let x_t = job.state().to_vec();
    diffusion::run_to_completion(&m, &mut [&mut job]).unwrap();
    // One DDIM step from T−1 to the clean level returns the network's x0 exactly.
    let x = candle_core::Tensor::from_vec(x_t, (rows, 50, 3), &Device::Cpu).unwrap();
    let t = candle_core::Tensor::from_vec(vec![99f32; rows], rows, &Device::Cpu).unwrap();
    let refs: Vec<&PreparedRig> = (0..rows).map(|_| r.as_ref()).collect();
    let direct: Vec<f32> = m
        .forward(&refs, &x, &t)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let d = max_abs_diff(job.output().unwrap(), &direct);
    assert!(d < 1e-5, "sliced vs whole batch differ by {d}");
}

#[test]
fn guided_batches_are_sliced_without_changing_results() {
    // 45 rows × 10 nodes = 450 guided tokens: the engine takes the gradient in slices.
    // Deterministic DDIM from a given start, so each row alone must give the same pose.
    let m = model(8);
    let r = rig(&m, 10, 9);
    let (rows, n) = (45, 10);
    let sampler = Sampler::Ddim {
        steps: 4,
        eta: 0.0,
        shift: 1.0,
    };
    let spec = JobSpec {
        kind: JobKind::Sample(sampler),
        rows,
        seed: 11,
        start: None,
    };
    let start = Job::new(r.clone(), spec, m.schedule())
        .unwrap()
        .state()
        .to_vec();
    let g = handles();
    let batch =
        diffusion::guided(&m, &r, rows, sampler, g.clone(), 0, Some(start.clone())).unwrap();
    let free = diffusion::guided(
        &m,
        &r,
        rows,
        sampler,
        Guidance {
            scale: 0.0,
            ..g.clone()
        },
        0,
        Some(start.clone()),
    )
    .unwrap();
    assert!(max_abs_diff(&batch, &free) > 1e-3, "the guidance must act");
    for row in [0, 21, 44] {
        let one = start[row * n * 3..(row + 1) * n * 3].to_vec();
        let alone = diffusion::guided(&m, &r, 1, sampler, g.clone(), 0, Some(one)).unwrap();
        let d = max_abs_diff(&alone, &batch[row * n * 3..(row + 1) * n * 3]);
        assert!(d < 1e-4, "row {row}: sliced batch vs alone differ by {d}");
    }
}

#[test]
fn self_conditioning_carries_each_estimate_to_the_next_move() {
    let cfg = models::net::DenoiserConfig {
        self_condition: true,
        ..small_config()
    };
    let (mut m, varmap) = net_common::random_model(&cfg, 31);
    m.set_ops(models::net::Ops::Fused);
    let (r1, r2) = (rig(&m, 10, 32), rig(&m, 6, 33));
    let s = m.schedule().clone();
    let ddim = Sampler::Ddim {
        steps: 9,
        eta: 1.0,
        shift: 1.0,
    };
    let specs = [
        (r1.clone(), JobKind::Sample(Sampler::Ddpm), 2),
        (r2.clone(), JobKind::Sample(ddim), 3),
        (
            r1.clone(),
            JobKind::Guided {
                sampler: ddim,
                guidance: handles(),
            },
            2,
        ),
    ];
    let job = |k: usize| {
        let (r, kind, rows) = &specs[k];
        let spec = JobSpec {
            kind: kind.clone(),
            rows: *rows,
            seed: 40 + k as u64,
            start: None,
        };
        Job::new(r.clone(), spec, &s).unwrap()
    };
    let alone = |m: &Denoiser, k: usize| {
        let mut j = job(k);
        diffusion::run_to_completion(m, &mut [&mut j]).unwrap();
        j.into_output().unwrap()
    };
    let first: Vec<Vec<f32>> = (0..specs.len()).map(|k| alone(&m, k)).collect();
    assert!(first.iter().flatten().all(|v| v.is_finite()));
    assert_eq!(first[1], alone(&m, 1), "same seed → bit-identical");

    // Batched with jobs that start late (so some rows have an estimate and some none yet),
    // every job gets what it gets alone.
    let mut together: Vec<Job> = (0..specs.len()).map(job).collect();
    let mut steps = 0;
    while together.iter().any(|j| !j.is_done()) {
        let mut refs: Vec<&mut Job> = together
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| *i == 0 || steps >= 4 * i)
            .map(|(_, j)| j)
            .collect();
        step_jobs(&m, &s, &mut refs).unwrap();
        steps += 1;
    }
    for (k, j) in together.iter().enumerate() {
        let d = max_abs_diff(j.output().unwrap(), &first[k]);
        assert!(d < 1e-4, "job {k}: batched vs alone differ by {d}");
    }

    // The estimate is read: with the input's weight zeroed, every job's samples change.
    {
        let data = varmap.data().lock().unwrap();
        let w = data.get("in_sc.weight").expect("in_sc.weight");
        w.set(&w.zeros_like().unwrap()).unwrap();
    }
    for (k, before) in first.iter().enumerate() {
        let d = max_abs_diff(&alone(&m, k), before);
        assert!(d > 1e-3, "job {k}: the estimate had no effect ({d})");
    }
}
