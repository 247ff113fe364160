//! The collectives against a naive sum, local against tcp bit for bit, and the failure modes.

use std::net::TcpListener;
use std::time::{Duration, Instant};

use super::local::LocalCollective;
use super::tcp::{AbortHandle, TcpCollective, TcpGroupConfig};
use super::*;
use crate::rng::Rng;

fn inputs(world: usize, len: usize, seed: u64) -> Vec<Vec<f32>> {
    (0..world)
        .map(|r| {
            let mut rng = Rng::derive(seed, "collective-test", r as u64);
            (0..len).map(|_| rng.normal() as f32).collect()
        })
        .collect()
}

/// Run `f` on every rank in its own thread; results in rank order.
fn on_ranks<C: Collective + 'static, T: Send + 'static>(
    group: Vec<C>,
    f: impl Fn(&mut C) -> T + Send + Sync + Clone + 'static,
) -> Vec<T> {
    let handles: Vec<_> = group
        .into_iter()
        .map(|mut c| {
            let f = f.clone();
            std::thread::spawn(move || f(&mut c))
        })
        .collect();
    handles.into_iter().map(|h| h.join().expect("rank thread panicked")).collect()
}

fn tcp_configs(world: usize, token: &str, timeout: Duration) -> Vec<(TcpGroupConfig, TcpListener)> {
    let listeners: Vec<TcpListener> = (0..world).map(|_| TcpListener::bind("127.0.0.1:0").unwrap()).collect();
    let peers: Vec<String> = listeners.iter().map(|l| l.local_addr().unwrap().to_string()).collect();
    listeners
        .into_iter()
        .enumerate()
        .map(|(rank, l)| {
            (
                TcpGroupConfig {
                    rank,
                    peers: peers.clone(),
                    token: token.into(),
                    generation: 3,
                    group_id: b"group of 3".to_vec(),
                    timeout,
                    cancel: None,
                },
                l,
            )
        })
        .collect()
}

fn tcp_group(world: usize) -> Vec<TcpCollective> {
    let handles: Vec<_> = tcp_configs(world, "secret", Duration::from_secs(20))
        .into_iter()
        .map(|(cfg, l)| std::thread::spawn(move || TcpCollective::connect_with(&cfg, l).unwrap()))
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

fn all_reduce_on<C: Collective + 'static>(group: Vec<C>, data: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let data = data.to_vec();
    on_ranks(group, move |c| {
        let mut mine = data[c.rank()].clone();
        c.all_reduce_sum(&mut mine).unwrap();
        mine
    })
}

#[test]
fn ring_sum_equals_the_naive_sum_for_every_world_and_awkward_lengths() {
    for world in 1usize..=8 {
        for len in [0, 1, world.saturating_sub(1), world + 1, 7 * world + 3, 1000] {
            let data = inputs(world, len, (world * 1000 + len) as u64);
            let naive: Vec<f64> = (0..len).map(|i| data.iter().map(|d| d[i] as f64).sum()).collect();
            let out = all_reduce_on(LocalCollective::group(world, Duration::from_secs(10)), &data);
            for (r, got) in out.iter().enumerate() {
                assert_eq!(got.len(), len);
                for i in 0..len {
                    assert!((got[i] as f64 - naive[i]).abs() < 1e-4, "world {world} len {len} rank {r} elem {i}");
                }
                assert_eq!(got, &out[0], "ranks must end with identical values");
            }
        }
    }
}

#[test]
fn local_and_tcp_agree_bit_for_bit_and_repeat_exactly() {
    // Long enough for several pipelined chunks per segment.
    let world = 3;
    let len = 3 * ring::CHUNK_ELEMS + 12_345;
    let data = inputs(world, len, 9);
    let local = all_reduce_on(LocalCollective::group(world, Duration::from_secs(20)), &data);
    let tcp = all_reduce_on(tcp_group(world), &data);
    let again = all_reduce_on(LocalCollective::group(world, Duration::from_secs(20)), &data);
    for r in 0..world {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&local[r]), bits(&tcp[r]), "rank {r}: local vs tcp");
        assert_eq!(bits(&local[r]), bits(&again[r]), "rank {r}: two local runs");
    }
}

#[test]
fn broadcast_barrier_mean_and_buckets() {
    let world = 4;
    let out = on_ranks(LocalCollective::group(world, Duration::from_secs(10)), |c| {
        let mut b = vec![c.rank() as f32; 5];
        c.broadcast(&mut b, 2).unwrap();
        c.barrier().unwrap();
        let mut m = vec![c.rank() as f32 + 1.0; 3];
        c.all_reduce_mean(&mut m).unwrap();
        let mut long: Vec<f32> = (0..10).map(|i| (i + c.rank()) as f32).collect();
        all_reduce_sum_bucketed(c, &mut long, 3).unwrap();
        (b, m, long, c.recorder().ops().count())
    });
    for (b, m, long, ops) in out {
        assert_eq!(b, vec![2.0; 5]);
        assert_eq!(m, vec![2.5; 3]);
        assert_eq!(long, (0..10).map(|i| (4 * i + 6) as f32).collect::<Vec<_>>());
        assert_eq!(ops, 1 + 1 + 1 + 4, "the flight recorder saw every op");
    }
}

#[test]
fn a_killed_peer_is_a_prompt_error_naming_it() {
    let timeout = Duration::from_secs(30);
    let cfgs = tcp_configs(3, "secret", timeout);
    let handles: Vec<_> = cfgs
        .into_iter()
        .map(|(cfg, l)| {
            std::thread::spawn(move || {
                let mut c = TcpCollective::connect_with(&cfg, l).unwrap();
                if cfg.rank == 2 {
                    return Ok(Duration::ZERO); // rank 2 dies: its sockets close
                }
                std::thread::sleep(Duration::from_millis(200));
                let started = Instant::now();
                let mut data = vec![1.0f32; 100_000];
                c.all_reduce_sum(&mut data).map(|_| started.elapsed())
            })
        })
        .collect();
    let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let err = results[0].as_ref().expect_err("rank 0 must fail").to_string();
    assert!(err.contains("rank 2 (127.0.0.1:"), "{err}");
    assert!(results[1].is_err(), "rank 1 must fail too");
}

#[test]
fn a_wrong_token_a_stale_generation_or_another_group_is_refused() {
    for bad in ["token", "generation", "group"] {
        let mut cfgs = tcp_configs(2, "secret", Duration::from_secs(2));
        match bad {
            "token" => cfgs[1].0.token = "guess".into(),
            "generation" => cfgs[1].0.generation = 2,
            _ => cfgs[1].0.group_id = b"another group".to_vec(),
        }
        let handles: Vec<_> = cfgs
            .into_iter()
            .map(|(cfg, l)| std::thread::spawn(move || TcpCollective::connect_with(&cfg, l).map(|_| ())))
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        let err = results[1].as_ref().expect_err("the stranger must be refused").to_string();
        let expect = match bad {
            "token" => "wrong job token",
            "generation" => "generation 2 is not the current generation 3",
            _ => "another communicator group",
        };
        assert!(err.contains("refused") && err.contains(expect), "{err}");
        assert!(results[0].is_err(), "rank 0 never got a valid predecessor");
    }
}

#[test]
fn an_abort_breaks_a_collective_waiting_on_a_hung_peer() {
    // Rank 2 connects and then never takes part (hung, sockets open): without the abort, ranks 0
    // and 1 would wait for the whole 60 s timeout.
    let cfgs = tcp_configs(3, "secret", Duration::from_secs(60));
    let (handle_tx, handle_rx) = std::sync::mpsc::channel();
    let handles: Vec<_> = cfgs
        .into_iter()
        .map(|(cfg, l)| {
            let handle_tx = handle_tx.clone();
            std::thread::spawn(move || {
                let mut c = TcpCollective::connect_with(&cfg, l).unwrap();
                if cfg.rank == 2 {
                    // Returned alive: its sockets stay open, like a stopped process's.
                    return Ok((Duration::ZERO, c));
                }
                handle_tx.send(c.abort_handle()).unwrap();
                let started = Instant::now();
                let mut data = vec![1.0f32; 100_000];
                c.all_reduce_sum(&mut data).map(|_| (started.elapsed(), c))
            })
        })
        .collect();
    let aborters: Vec<_> = (0..2).map(|_| handle_rx.recv().unwrap()).collect();
    std::thread::sleep(Duration::from_millis(300));
    let aborted_at = Instant::now();
    aborters.iter().for_each(AbortHandle::abort);
    let mut results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let _hung = results.pop();
    for (rank, r) in results.iter().enumerate() {
        assert!(r.is_err(), "rank {rank} must fail after the abort");
    }
    assert!(aborted_at.elapsed() < Duration::from_secs(10), "the abort took {:?}", aborted_at.elapsed());
}
