//! The same invariants over every (task, occlusion) pair, in the spirit of dm_control's `suite_test.py`.

use fbm::env::{
    Domain, Dynamics, EPISODE_STEPS, Env, Environment, Occluded, Occlusion, Simulator, Task,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const OCCLUSIONS: [Occlusion; 5] = [
    Occlusion::None,
    Occlusion::Noisy { std: 0.2 },
    Occlusion::Flickering { p: 0.2 },
    Occlusion::Sensors { p: 0.2 },
    Occlusion::Velocities,
];

fn make(task: Task, occlusion: Occlusion, seed: u64) -> Occluded<Env> {
    Occluded::new(
        Env::new(task, seed, Dynamics::default()).unwrap(),
        occlusion,
        seed + 1000,
    )
}

/// Runs one full episode with a seeded random policy; returns (observations, rewards, number of steps).
fn episode(env: &mut impl Environment, policy_seed: u64) -> (Vec<Vec<f32>>, Vec<f64>, usize) {
    let mut rng = StdRng::seed_from_u64(policy_seed);
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).unwrap();
    let mut all = vec![obs.clone()];
    let mut rewards = Vec::new();
    let mut action = vec![0.0f32; env.act_dim()];
    loop {
        action
            .iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..=1.0));
        let info = env.step(&action, &mut obs).unwrap();
        all.push(obs.clone());
        rewards.push(info.reward);
        if info.last {
            break;
        }
        assert!(
            rewards.len() < EPISODE_STEPS,
            "episode did not end after {EPISODE_STEPS} steps"
        );
    }
    let n = rewards.len();
    (all, rewards, n)
}

#[test]
fn every_task_and_occlusion_conforms() {
    for task in Task::all() {
        for occlusion in OCCLUSIONS {
            let what = format!("{task} / {occlusion}");
            let mut env = make(task, occlusion, 3);
            assert_eq!(env.obs_dim(), task.domain.obs_dim(), "{what}");
            assert_eq!(env.act_dim(), task.domain.act_dim(), "{what}");
            let (obs, rewards, n) = episode(&mut env, 11);
            assert_eq!(n, EPISODE_STEPS, "{what}: episode length");
            for (t, o) in obs.iter().enumerate() {
                assert_eq!(
                    o.len(),
                    task.domain.obs_dim(),
                    "{what}: observation {t} shape"
                );
                assert!(
                    o.iter().all(|x| x.is_finite()),
                    "{what}: observation {t} not finite: {o:?}"
                );
            }
            for (t, r) in rewards.iter().enumerate() {
                assert!(
                    (0.0..=1.0).contains(r),
                    "{what}: reward {r} at step {t} outside [0, 1]"
                );
            }
            if occlusion == Occlusion::None {
                // consecutive observations are not aliased
                let same = obs.windows(2).filter(|w| w[0] == w[1]).count();
                assert_eq!(same, 0, "{what}: {same} consecutive identical observations");
            }
            assert_eq!(
                env.simulator().physics().warning_count(),
                0,
                "{what}: MuJoCo warnings"
            );
        }
    }
}

#[test]
fn determinism_under_a_seed() {
    for task in [
        Task::all().next().unwrap(),
        "cheetah_run".parse().unwrap(),
        "quadruped_jump".parse().unwrap(),
    ] {
        for occlusion in OCCLUSIONS {
            let (a, ra, _) = episode(&mut make(task, occlusion, 5), 1);
            let (b, rb, _) = episode(&mut make(task, occlusion, 5), 1);
            assert_eq!(
                a, b,
                "{task} / {occlusion}: observations differ under the same seed"
            );
            assert_eq!(
                ra, rb,
                "{task} / {occlusion}: rewards differ under the same seed"
            );
        }
    }
}

#[test]
fn initial_state_is_randomised() {
    for domain in Domain::ALL {
        let task = domain.tasks().next().unwrap();
        let mut starts = Vec::new();
        let mut obs = vec![0.0f32; domain.obs_dim()];
        // across seeds
        for seed in 0..4 {
            let mut env = Env::new(task, seed, Dynamics::default()).unwrap();
            env.reset(&mut obs).unwrap();
            starts.push(env.simulator().state());
        }
        // across consecutive resets of one env
        let mut env = Env::new(task, 0, Dynamics::default()).unwrap();
        for _ in 0..3 {
            env.reset(&mut obs).unwrap();
            starts.push(env.simulator().state());
        }
        for i in 0..starts.len() {
            for j in i + 1..starts.len() {
                if (i, j) == (0, 4) {
                    assert_eq!(
                        starts[i], starts[j],
                        "{domain}: seed 0 must give the same first reset"
                    );
                } else {
                    assert_ne!(
                        starts[i], starts[j],
                        "{domain}: resets {i} and {j} are identical"
                    );
                }
            }
        }
    }
}

#[test]
fn reset_states_are_valid() {
    for domain in Domain::ALL {
        let mut sim = Simulator::new(domain, Dynamics::default()).unwrap();
        let mut rng = StdRng::seed_from_u64(9);
        for _ in 0..5 {
            sim.reset(&mut rng).unwrap();
            let p = sim.physics();
            assert!(p.state().iter().all(|x| x.is_finite()));
            match domain {
                Domain::Walker => {
                    // limited joints within their ranges, velocities zero, no settling
                    for j in 0..p.joint_types().len() {
                        if p.joint_limited()[j] {
                            let (lo, hi) = p.joint_range(j);
                            let q = p.qpos()[p.joint_qpos_adr(j)];
                            assert!(lo <= q && q <= hi);
                        }
                    }
                    assert!(p.qvel().iter().all(|&v| v == 0.0));
                    assert!((-std::f64::consts::PI..=std::f64::consts::PI).contains(&p.qpos()[2]));
                }
                Domain::Cheetah => {
                    // settled for 200 steps, clock reset
                    assert_eq!(p.time(), 0.0);
                    assert!(p.qvel().iter().any(|&v| v != 0.0));
                }
                Domain::Quadruped => {
                    let q = &p.qpos()[3..7];
                    assert!(
                        (q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-12,
                        "unit quaternion"
                    );
                    assert_eq!(p.ncon(), 0, "contact-free start");
                    assert!(
                        p.qpos()[7..].iter().all(|&x| x == 0.0)
                            && p.qvel().iter().all(|&x| x == 0.0)
                    );
                    assert_eq!(&p.qpos()[..2], &[0.0, 0.0]);
                }
            }
        }
    }
}

#[test]
fn occlusions_have_the_stated_statistics() {
    let task: Task = "walker_walk".parse().unwrap();
    let n = 4000;
    // noisy: the difference from the true observation has mean 0 and standard deviation σ
    let mut env = make(task, Occlusion::Noisy { std: 0.2 }, 1);
    let mut obs = vec![0.0f32; 24];
    let (mut s, mut s2, mut k) = (0.0f64, 0.0f64, 0usize);
    env.reset(&mut obs).unwrap();
    for t in 0..n {
        let a = vec![((t % 7) as f32 / 3.0 - 1.0).clamp(-1.0, 1.0); 6];
        let info = env.step(&a, &mut obs).unwrap();
        let truth = env.simulator().observation();
        for (o, x) in obs.iter().zip(&truth) {
            let d = (*o - *x) as f64;
            s += d;
            s2 += d * d;
            k += 1;
        }
        if info.last {
            env.reset(&mut obs).unwrap();
        }
    }
    let mean = s / k as f64;
    let std = (s2 / k as f64 - mean * mean).sqrt();
    assert!(mean.abs() < 0.005, "noise mean {mean}");
    assert!((std - 0.2).abs() < 0.005, "noise std {std}");
    // flickering: the whole observation is zero with probability p, otherwise exact
    let mut env = make(task, Occlusion::Flickering { p: 0.2 }, 2);
    env.reset(&mut obs).unwrap();
    let mut zeroed = 0;
    for t in 0..n {
        let a = vec![((t % 5) as f32 / 2.0 - 1.0).clamp(-1.0, 1.0); 6];
        let info = env.step(&a, &mut obs).unwrap();
        if obs.iter().all(|&x| x == 0.0) {
            zeroed += 1;
        } else {
            assert_eq!(
                obs,
                env.simulator().observation(),
                "a flickering frame is either zero or exact"
            );
        }
        if info.last {
            env.reset(&mut obs).unwrap();
        }
    }
    let p = zeroed as f64 / n as f64;
    // 4000 Bernoulli(0.2) draws: standard error 0.0063
    assert!((p - 0.2).abs() < 0.025, "flicker rate {p}");
    // sensors: each entry zero with probability p on its own, the others exact
    let mut env = make(task, Occlusion::Sensors { p: 0.2 }, 3);
    env.reset(&mut obs).unwrap();
    let (mut dropped, mut entries, mut whole_rows) = (0usize, 0usize, 0usize);
    let mut per_dim = [0usize; 24];
    for t in 0..n {
        let a = vec![((t % 3) as f32 - 1.0).clamp(-1.0, 1.0); 6];
        let info = env.step(&a, &mut obs).unwrap();
        let truth = env.simulator().observation();
        let mut zeros = 0;
        for (i, (o, x)) in obs.iter().zip(&truth).enumerate() {
            if *o == 0.0 && *x != 0.0 {
                dropped += 1;
                zeros += 1;
                per_dim[i] += 1;
            } else {
                assert_eq!(o, x, "an entry is either dropped or exact");
            }
            entries += usize::from(*x != 0.0);
        }
        whole_rows += usize::from(zeros == obs.len());
        if info.last {
            env.reset(&mut obs).unwrap();
        }
    }
    let p = dropped as f64 / entries as f64;
    // 96,000 Bernoulli(0.2) draws: standard error 0.0013
    assert!((p - 0.2).abs() < 0.006, "sensor drop rate {p}");
    // independent per entry: every dimension drops at about p, whole rows almost never (0.2^24)
    for (i, &k) in per_dim.iter().enumerate() {
        let q = k as f64 / n as f64;
        assert!((q - 0.2).abs() < 0.04, "dimension {i} drops at {q}");
    }
    assert_eq!(whole_rows, 0);
    for (s, want) in [
        ("sensors", Occlusion::Sensors { p: 0.2 }),
        ("sensors:0.05", Occlusion::Sensors { p: 0.05 }),
    ] {
        let o: Occlusion = s.parse().unwrap();
        assert_eq!(o, want);
        assert_eq!(o.to_string().parse::<Occlusion>().unwrap(), o);
    }
    let e = "sensors:1.5".parse::<Occlusion>().unwrap_err();
    assert!(e.contains("must be in [0, 1]"), "{e}");
}

/// `occluded` (algorithms §6): the velocity entries are zero at every step and the others exact; walker keeps
/// its 14 orientations and the height, cheetah its 8 positions, quadruped its 44 egocentric entries, the
/// torso's upright and the 24 force/torque entries.
#[test]
fn occluded_removes_exactly_the_velocities() {
    for (domain, kept) in [
        (Domain::Walker, 15),
        (Domain::Cheetah, 8),
        (Domain::Quadruped, 44 + 1 + 24),
    ] {
        let task = domain.tasks().next().unwrap();
        let vel: Vec<bool> = (0..domain.obs_dim())
            .map(|i| domain.velocities().iter().any(|r| r.contains(&i)))
            .collect();
        assert_eq!(vel.iter().filter(|v| !**v).count(), kept, "{domain}");
        let mut env = make(task, Occlusion::Velocities, 5);
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).unwrap();
        let mut moving = vec![false; obs.len()];
        for t in 0..50 {
            let a = vec![((t % 3) as f32 - 1.0) * 0.8; env.act_dim()];
            env.step(&a, &mut obs).unwrap();
            let truth = env.simulator().observation();
            for (i, (o, x)) in obs.iter().zip(&truth).enumerate() {
                if vel[i] {
                    assert_eq!(*o, 0.0, "{domain}: velocity entry {i} kept");
                    moving[i] |= *x != 0.0;
                } else {
                    assert_eq!(o, x, "{domain}: entry {i} changed");
                }
            }
        }
        // the removed entries are live velocities, not entries that are zero anyway
        assert!(
            vel.iter().zip(&moving).all(|(v, m)| !v || *m),
            "{domain}: a removed entry never moved"
        );
    }
    let o: Occlusion = "occluded".parse().unwrap();
    assert_eq!(o, Occlusion::Velocities);
    assert_eq!(o.to_string(), "occluded");
    assert_eq!(o.name(), "occluded");
    let e = "occluded:0.2".parse::<Occlusion>().unwrap_err();
    assert!(e.contains("takes no parameter"), "{e}");
}

#[test]
fn dynamics_scaling_with_and_without_set_const() {
    for domain in Domain::ALL {
        let nominal = Simulator::new(domain, Dynamics::default()).unwrap();
        let k = 2.0;
        let consistent = Simulator::new(
            domain,
            Dynamics {
                mass: k,
                damping: 1.5,
                set_const: true,
            },
        )
        .unwrap();
        let published = Simulator::new(
            domain,
            Dynamics {
                mass: k,
                damping: 1.5,
                set_const: false,
            },
        )
        .unwrap();
        let (p0, p1, p2) = (nominal.physics(), consistent.physics(), published.physics());
        for b in 0..p0.body_mass().len() {
            assert_eq!(p1.body_mass()[b], k * p0.body_mass()[b]);
            assert_eq!(p2.body_mass()[b], k * p0.body_mass()[b]);
            // with mj_setConst the subtree masses follow; without it they are stale (environments §10)
            assert!((p1.body_subtreemass()[b] - k * p0.body_subtreemass()[b]).abs() < 1e-9);
            assert_eq!(p2.body_subtreemass()[b], p0.body_subtreemass()[b]);
        }
        for j in 0..p0.dof_damping().len() {
            assert_eq!(p1.dof_damping()[j], 1.5 * p0.dof_damping()[j]);
        }
    }
    // The published (stale) behaviour multiplies walker's centre-of-mass velocity sensor by k.
    let state = {
        let mut s = vec![0.0; 18];
        s[1] = 0.3; // rootx
        s[9] = 0.5; // rootz velocity
        s[10] = 1.0; // rootx velocity
        s
    };
    let mut vx = Vec::new();
    for set_const in [true, false] {
        let mut sim = Simulator::new(
            Domain::Walker,
            Dynamics {
                mass: 2.0,
                damping: 2.0,
                set_const,
            },
        )
        .unwrap();
        sim.set_state(&state).unwrap();
        vx.push(sim.physics().sensordata()[0]);
    }
    assert!(
        (vx[0] - 1.0).abs() < 1e-9,
        "consistent COM x velocity {}",
        vx[0]
    );
    assert!((vx[1] - 2.0).abs() < 1e-9, "stale COM x velocity {}", vx[1]);
}

#[test]
fn rollouts_do_not_depend_on_the_thread_count() {
    let task: Task = "cheetah_run".parse().unwrap();
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            fbm::rollout::random_policy_returns(
                task,
                3,
                42,
                Occlusion::Noisy { std: 0.2 },
                Dynamics::default(),
                &|| {},
            )
            .unwrap()
            .into_iter()
            .map(|e| e.per_task)
            .collect::<Vec<_>>()
        })
    };
    assert_eq!(run(1), run(2));
}

/// The rollout runner in lockstep gives every episode exactly what it gets run alone (each episode's
/// environment and policy stream are its own), and hands observers the actions and observations it stepped.
#[test]
fn lockstep_rollouts_equal_episodes_run_alone() {
    use fbm::rollout::{RandomPolicy, run};
    let task: Task = "walker_walk".parse().unwrap();
    let make = |e: u64| make(task, Occlusion::Noisy { std: 0.1 }, 100 + e);
    let mut envs: Vec<_> = (0..3).map(make).collect();
    let mut policy = RandomPolicy::new([7, 8, 9], task.domain.act_dim());
    let od = task.domain.obs_dim();
    let mut last_obs = Vec::new();
    let mut steps = 0;
    let together = run(
        &mut envs,
        &mut policy,
        |_, _| {},
        |s| {
            steps = s.t;
            last_obs = s.obs.to_vec();
        },
    )
    .unwrap();
    assert_eq!(steps, fbm::env::EPISODE_STEPS);
    for e in 0..3 {
        let mut alone = [make(e as u64)];
        let mut p = RandomPolicy::new([7 + e as u64], task.domain.act_dim());
        let mut obs = Vec::new();
        let r = run(&mut alone, &mut p, |_, _| {}, |s| obs = s.obs.to_vec()).unwrap();
        assert_eq!(r[0], together[e], "episode {e}: return");
        assert_eq!(
            obs,
            last_obs[e * od..(e + 1) * od],
            "episode {e}: last observation"
        );
    }
}
