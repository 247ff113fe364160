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

// ---- reduce-scatter and all-gather ----

/// Test hook for `reduce_scatter_then_die`: a link that, once `sends` chunks have gone, kills
/// the transport under it (`kill`) and fails, as a rank whose process dies mid-operation.
pub(super) struct Dying<'a, L> {
    link: &'a mut L,
    sends_left: usize,
    kill: fn(&mut L),
}

impl<'a, L: ring::RingLink> Dying<'a, L> {
    pub(super) fn new(link: &'a mut L, sends: usize, kill: fn(&mut L)) -> Self {
        Dying { link, sends_left: sends, kill }
    }
}

impl<L: ring::RingLink> ring::RingLink for Dying<'_, L> {
    fn send(&mut self, chunk: &[f32]) -> crate::Result<()> {
        if self.sends_left == 0 {
            (self.kill)(self.link);
            return Err(crate::Error::Invalid("test: this rank died mid-operation".into()));
        }
        self.sends_left -= 1;
        self.link.send(chunk)
    }
    fn recv(&mut self, out: &mut [f32]) -> crate::Result<()> {
        self.link.recv(out)
    }
    fn recv_add(&mut self, acc: &mut [f32]) -> crate::Result<()> {
        self.link.recv_add(acc)
    }
    fn flush(&mut self) -> crate::Result<()> {
        self.link.flush()
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// What one rank saw: the all-reduce, the owned part after the reduce-scatter, and the buffer
/// after the all-gather that followed it.
#[derive(Clone, Debug)]
struct Halves {
    all_reduce: Vec<f32>,
    owned: Vec<f32>,
    gathered: Vec<f32>,
}

/// Every rank: all-reduce (over `parts`, or plain when `None`), then reduce-scatter and
/// all-gather of the same input, with the non-owned parts poisoned between the two halves (the
/// all-gather must read only the owned part).
fn halves_on<C: Collective + 'static>(group: Vec<C>, data: &[Vec<f32>], parts: Option<Parts>) -> Vec<Halves> {
    let data = data.to_vec();
    on_ranks(group, move |c| {
        let (rank, n) = (c.rank(), c.world_size());
        let mine = data[rank].clone();
        let mut all_reduce = mine.clone();
        let mut halves = mine.clone();
        let p = parts.clone().unwrap_or_else(|| Parts::even(mine.len(), n));
        match &parts {
            None => {
                c.all_reduce_sum(&mut all_reduce).unwrap();
                c.reduce_scatter_sum(&mut halves).unwrap();
            }
            Some(p) => {
                c.all_reduce_sum_parts(&mut all_reduce, p).unwrap();
                c.reduce_scatter_sum_parts(&mut halves, p).unwrap();
            }
        }
        let own = p.part(rank);
        let owned = halves[own.clone()].to_vec();
        halves[..own.start].fill(f32::NAN);
        halves[own.end..].fill(f32::NAN);
        match &parts {
            None => c.all_gather(&mut halves).unwrap(),
            Some(p) => c.all_gather_parts(&mut halves, p).unwrap(),
        }
        Halves { all_reduce, owned, gathered: halves }
    })
}

/// The identity on every rank, ranks agree, and the sum is right.
fn assert_halves(what: &str, data: &[Vec<f32>], parts: &Parts, out: &[Halves]) {
    let len = parts.len();
    let naive: Vec<f64> = (0..len).map(|i| data.iter().map(|d| d[i] as f64).sum()).collect();
    for (r, h) in out.iter().enumerate() {
        assert_eq!(
            bits(&h.gathered),
            bits(&h.all_reduce),
            "{what}: rank {r}: reduce-scatter + all-gather vs all-reduce"
        );
        assert_eq!(bits(&h.owned), bits(&h.all_reduce[parts.part(r)]), "{what}: rank {r}: the owned part");
        assert_eq!(bits(&h.all_reduce), bits(&out[0].all_reduce), "{what}: rank {r} vs rank 0");
        for i in 0..len {
            assert!((h.all_reduce[i] as f64 - naive[i]).abs() < 1e-4, "{what}: rank {r} elem {i}");
        }
    }
}

fn lengths(world: usize) -> Vec<usize> {
    // Empty, shorter than the world, not divisible, divisible, several chunks per part.
    let mut l = vec![0, 1, world.saturating_sub(1), world + 1, 7 * world + 3, 1000, 1000 * world];
    if world >= 3 {
        l.push(2 * world * ring::CHUNK_ELEMS + 7);
    }
    l
}

#[test]
fn reduce_scatter_then_all_gather_is_the_all_reduce_bit_for_bit_on_local_and_tcp() {
    for world in 1usize..=4 {
        for len in lengths(world) {
            let data = inputs(world, len, (world * 7919 + len) as u64);
            let what = format!("world {world} len {len}");
            let parts = Parts::even(len, world);
            let local = halves_on(LocalCollective::group(world, Duration::from_secs(20)), &data, None);
            assert_halves(&format!("{what} local"), &data, &parts, &local);
            let tcp = halves_on(tcp_group(world), &data, None);
            assert_halves(&format!("{what} tcp"), &data, &parts, &tcp);
            for r in 0..world {
                assert_eq!(bits(&local[r].all_reduce), bits(&tcp[r].all_reduce), "{what}: rank {r} local vs tcp");
                assert_eq!(bits(&local[r].owned), bits(&tcp[r].owned), "{what}: rank {r} local vs tcp owned");
                assert_eq!(parts.part(r), segment(len, world, r), "the even parts are the segments");
            }
        }
    }
}

#[test]
fn caller_partitions_unequal_empty_or_single_owner_keep_the_identity() {
    for world in 2usize..=4 {
        let len = 3 * ring::CHUNK_ELEMS / 2 + 11; // parts of more than one chunk
        let data = inputs(world, len, 77 + world as u64);
        let mut layouts = vec![
            // One rank owns everything (a ring reduce to it), the others nothing.
            Parts::from_lens(&(0..world).map(|k| if k == world - 1 { len } else { 0 }).collect::<Vec<_>>()),
            // Unequal and aligned to 64, the last takes the rest.
            Parts::from_bounds((0..world).map(|k| k * (len / world) / 64 * 64).chain([len]).collect()).unwrap(),
            // Empty parts in the middle.
            Parts::from_lens(
                &(0..world)
                    .map(|k| {
                        if k == 0 {
                            len / 3
                        } else if k == world - 1 {
                            len - len / 3
                        } else {
                            0
                        }
                    })
                    .collect::<Vec<_>>(),
            ),
        ];
        layouts.push(Parts::even(len, world));
        for parts in layouts {
            let what = format!("world {world} parts {:?}", parts.bounds());
            let local = halves_on(LocalCollective::group(world, Duration::from_secs(20)), &data, Some(parts.clone()));
            assert_halves(&format!("{what} local"), &data, &parts, &local);
            let tcp = halves_on(tcp_group(world), &data, Some(parts.clone()));
            assert_halves(&format!("{what} tcp"), &data, &parts, &tcp);
            for r in 0..world {
                assert_eq!(bits(&local[r].gathered), bits(&tcp[r].gathered), "{what}: rank {r} local vs tcp");
            }
            if parts == Parts::even(len, world) {
                let plain = all_reduce_on(LocalCollective::group(world, Duration::from_secs(20)), &data);
                assert_eq!(bits(&plain[0]), bits(&local[0].all_reduce), "{what}: all_reduce_sum is the even parts'");
            }
        }
    }
}

#[test]
fn two_ranks_reduce_the_same_whatever_the_partition_three_do_not_have_to() {
    // a + b == b + a: at 2 ranks every partition gives the plain all-reduce's bytes.
    let len = 4099;
    let data = inputs(2, len, 5);
    let plain = all_reduce_on(LocalCollective::group(2, Duration::from_secs(10)), &data);
    let skewed = Parts::from_lens(&[17, len - 17]);
    let out = halves_on(LocalCollective::group(2, Duration::from_secs(10)), &data, Some(skewed));
    assert_eq!(bits(&plain[0]), bits(&out[0].gathered));
}

/// A stage-2 exchange: the flat gradient in buckets through one reused bucket buffer; each rank
/// keeps only its part of `layout` in its shard, then rebuilds the full buffer from the shards.
fn sharded_exchange<C: Collective + 'static>(
    group: Vec<C>,
    data: &[Vec<f32>],
    bucket: usize,
    layout: Option<Parts>,
) -> Vec<(Vec<f32>, Vec<f32>)> {
    let data = data.to_vec();
    on_ranks(group, move |c| {
        let (rank, n) = (c.rank(), c.world_size());
        let flat = &data[rank];
        let len = flat.len();
        // Without a global layout each rank owns its even part of every bucket.
        let bucket_parts = |start: usize, end: usize| match &layout {
            Some(l) => l.within(start..end),
            None => Parts::even(end - start, n),
        };
        let starts: Vec<usize> = (0..len).step_by(bucket.max(1)).collect();
        let shard_len: usize = starts.iter().map(|&s| bucket_parts(s, (s + bucket).min(len)).part(rank).len()).sum();
        let mut shard = vec![0.0f32; shard_len];
        let mut buf = Vec::with_capacity(bucket);
        let mut at = 0;
        for &s in &starts {
            let e = (s + bucket).min(len);
            let parts = bucket_parts(s, e);
            buf.clear();
            buf.extend_from_slice(&flat[s..e]);
            let mine = parts.part(rank).len();
            c.reduce_scatter_sum_into(&mut buf, &parts, &mut shard[at..at + mine]).unwrap();
            at += mine;
        }
        assert_eq!(buf.capacity(), bucket, "one bucket buffer, reused");
        let mut rebuilt = vec![f32::NAN; len];
        let mut at = 0;
        for &s in &starts {
            let e = (s + bucket).min(len);
            let parts = bucket_parts(s, e);
            let mine = parts.part(rank).len();
            c.all_gather_from(&shard[at..at + mine], &parts, &mut rebuilt[s..e]).unwrap();
            at += mine;
        }
        (shard, rebuilt)
    })
}

#[test]
fn streamed_buckets_into_owned_shards_equal_the_bucketed_all_reduce() {
    for world in [2usize, 3, 4] {
        let (len, bucket) = (10_007, 1_536);
        let data = inputs(world, len, 300 + world as u64);
        // Per-bucket even parts: today's DDP path (all_reduce_sum_bucketed) bit for bit.
        let ddp = {
            let data = data.clone();
            on_ranks(LocalCollective::group(world, Duration::from_secs(20)), move |c| {
                let mut d = data[c.rank()].clone();
                all_reduce_sum_bucketed(c, &mut d, bucket).unwrap();
                d
            })
        };
        for (backend, out) in [
            ("local", sharded_exchange(LocalCollective::group(world, Duration::from_secs(20)), &data, bucket, None)),
            ("tcp", sharded_exchange(tcp_group(world), &data, bucket, None)),
        ] {
            for (r, (shard, rebuilt)) in out.iter().enumerate() {
                assert_eq!(bits(rebuilt), bits(&ddp[r]), "{backend} world {world} rank {r}: rebuilt vs all-reduce");
                let expect: Vec<f32> = (0..len)
                    .step_by(bucket)
                    .flat_map(|s| {
                        let e = (s + bucket).min(len);
                        let p = Parts::even(e - s, world).part(r);
                        ddp[r][s + p.start..s + p.end].to_vec()
                    })
                    .collect();
                assert_eq!(bits(shard), bits(&expect), "{backend} world {world} rank {r}: the shard");
            }
        }
        // A global contiguous layout (aligned to 128): the shard is exactly the rank's slice of
        // the flat space, and the unsharded counterpart is all_reduce_sum_bucketed_parts.
        let layout =
            Parts::from_bounds((0..world).map(|k| k * len / world / 128 * 128).chain([len]).collect()).unwrap();
        let unsharded = {
            let (data, layout) = (data.clone(), layout.clone());
            on_ranks(LocalCollective::group(world, Duration::from_secs(20)), move |c| {
                let mut d = data[c.rank()].clone();
                all_reduce_sum_bucketed_parts(c, &mut d, bucket, &layout).unwrap();
                d
            })
        };
        for (backend, out) in [
            (
                "local",
                sharded_exchange(
                    LocalCollective::group(world, Duration::from_secs(20)),
                    &data,
                    bucket,
                    Some(layout.clone()),
                ),
            ),
            ("tcp", sharded_exchange(tcp_group(world), &data, bucket, Some(layout.clone()))),
        ] {
            for (r, (shard, rebuilt)) in out.iter().enumerate() {
                assert_eq!(bits(rebuilt), bits(&unsharded[r]), "{backend} world {world} rank {r}: layout rebuilt");
                assert_eq!(bits(shard), bits(&unsharded[r][layout.part(r)]), "{backend} world {world} rank {r}");
            }
        }
    }
}

/// A collective with only the required methods: the trait's defaults for the rest.
struct OnlyAllReduce(LocalCollective);

impl Collective for OnlyAllReduce {
    fn rank(&self) -> usize {
        self.0.rank()
    }
    fn world_size(&self) -> usize {
        self.0.world_size()
    }
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> crate::Result<()> {
        self.0.all_reduce_sum(data)
    }
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> crate::Result<()> {
        self.0.broadcast(data, root)
    }
    fn recorder(&self) -> &FlightRecorder {
        self.0.recorder()
    }
}

#[test]
fn the_default_methods_keep_the_identity_and_gather_exact_bytes() {
    for world in [1usize, 3] {
        let len = 1001;
        let mut data = inputs(world, len, 11);
        // Signed zeros and odd values must come through the default all-gather unchanged.
        for d in data.iter_mut() {
            d[0] = -0.0;
            d[1] = 0.0;
            d[2] = f32::MIN_POSITIVE / 4.0;
        }
        let group: Vec<OnlyAllReduce> =
            LocalCollective::group(world, Duration::from_secs(10)).into_iter().map(OnlyAllReduce).collect();
        let out = halves_on(group, &data, None);
        assert_halves(&format!("defaults world {world}"), &data, &Parts::even(len, world), &out);
        let group: Vec<OnlyAllReduce> =
            LocalCollective::group(world, Duration::from_secs(10)).into_iter().map(OnlyAllReduce).collect();
        let gathered = {
            let data = data.clone();
            on_ranks(group, move |c| {
                let mut d = vec![f32::NAN; len];
                let parts = Parts::even(len, c.world_size());
                let own = parts.part(c.rank());
                c.all_gather_from(&data[c.rank()][own], &parts, &mut d).unwrap();
                d
            })
        };
        let parts = Parts::even(len, world);
        for got in &gathered {
            for k in 0..world {
                assert_eq!(bits(&got[parts.part(k)]), bits(&data[k][parts.part(k)]), "part {k} from its owner");
            }
        }
    }
}

/// Every misuse of a partition, each refused before anything is sent.
fn wrong_partitions(c: &mut dyn Collective) -> Vec<String> {
    let n = c.world_size();
    let mut d = vec![1.0f32; 10];
    let wrong_world = Parts::even(10, n + 1);
    let wrong_len = Parts::even(9, n);
    let mut errs = vec![
        c.reduce_scatter_sum_parts(&mut d, &wrong_world).unwrap_err().to_string(),
        c.all_gather_parts(&mut d, &wrong_len).unwrap_err().to_string(),
        c.all_reduce_sum_parts(&mut d, &wrong_len).unwrap_err().to_string(),
    ];
    let mut small = vec![0.0f32; 1];
    errs.push(c.reduce_scatter_sum_into(&mut d, &Parts::even(10, n), &mut small).unwrap_err().to_string());
    errs.push(c.all_gather_from(&small, &Parts::even(10, n), &mut d).unwrap_err().to_string());
    errs
}

#[test]
fn solo_is_the_identity_and_every_backend_refuses_a_wrong_partition() {
    let mut solo = Solo::default();
    let orig: Vec<f32> = (0..7).map(|i| i as f32 - 3.0).collect();
    let mut d = orig.clone();
    solo.reduce_scatter_sum(&mut d).unwrap();
    solo.all_gather(&mut d).unwrap();
    assert_eq!(d, orig);
    let mut out = vec![0.0; 7];
    solo.reduce_scatter_sum_into(&mut d, &Parts::even(7, 1), &mut out).unwrap();
    assert_eq!(out, orig);
    let mut back = vec![0.0; 7];
    solo.all_gather_from(&out, &Parts::even(7, 1), &mut back).unwrap();
    assert_eq!(back, orig);
    let err = solo.reduce_scatter_sum_parts(&mut d, &Parts::even(6, 1)).unwrap_err().to_string();
    assert!(err.contains("partition of 6 elements among 1 ranks, used on 7"), "{err}");
    let err = solo.all_gather_parts(&mut d, &Parts::even(7, 2)).unwrap_err().to_string();
    assert!(err.contains("among 2 ranks"), "{err}");

    // Checked before anything is sent, so a wrong call fails at once on every backend.
    for errs in on_ranks(LocalCollective::group(2, Duration::from_secs(5)), |c| wrong_partitions(c))
        .into_iter()
        .chain(on_ranks(tcp_group(2), |c| wrong_partitions(c)))
    {
        assert!(errs[0].contains("reduce-scatter") && errs[0].contains("among 3 ranks"), "{errs:?}");
        assert!(errs[1].contains("all-gather") && errs[1].contains("partition of 9"), "{errs:?}");
        assert!(errs[2].contains("all-reduce"), "{errs:?}");
        assert!(errs[3].contains("owns 5 elements") && errs[3].contains("has 1"), "{errs:?}");
        assert!(errs[4].contains("all-gather") && errs[4].contains("owns 5"), "{errs:?}");
    }
}

#[test]
fn partitions_are_checked_and_a_window_cuts_a_layout() {
    assert!(Parts::from_bounds(vec![0]).is_err());
    assert!(Parts::from_bounds(vec![1, 4]).is_err());
    assert!(Parts::from_bounds(vec![0, 5, 3]).is_err());
    let layout = Parts::from_bounds(vec![0, 10, 10, 25, 40]).unwrap();
    assert_eq!((layout.ranks(), layout.len(), layout.max_len(), layout.equal_len()), (4, 40, 15, None));
    assert_eq!(layout.within(5..30).bounds(), &[0, 5, 5, 20, 25]);
    assert_eq!(layout.within(12..20).bounds(), &[0, 0, 0, 8, 8]);
    assert_eq!(layout.within(40..40).bounds(), &[0, 0, 0, 0, 0]);
    assert_eq!(Parts::even(12, 4).equal_len(), Some(3));
    assert_eq!(Parts::even(2, 4).bounds(), &[0, 0, 1, 1, 2]);
    assert_eq!(Parts::from_lens(&[3, 0, 2]).bounds(), &[0, 3, 3, 5]);
}

#[test]
fn the_recorder_and_the_wait_time_see_the_halves() {
    let out = on_ranks(LocalCollective::group(3, Duration::from_secs(10)), |c| {
        let mut d = vec![1.0f32; 300];
        c.reduce_scatter_sum(&mut d).unwrap();
        c.all_gather(&mut d).unwrap();
        c.reduce_scatter_sum_into(&mut d, &Parts::even(300, 3), &mut [0.0; 100]).unwrap();
        let waited = c.take_wait_seconds();
        let ops: Vec<(&'static str, usize, bool)> = c.recorder().ops().map(|o| (o.op, o.bytes, o.ok)).collect();
        (ops, waited, c.take_wait_seconds())
    });
    for (ops, waited, again) in out {
        assert_eq!(
            ops,
            vec![("reduce_scatter", 1200, true), ("all_gather", 1200, true), ("reduce_scatter", 1200, true)]
        );
        assert!(waited >= 0.0 && again == 0.0);
    }
}

/// World 4, parts of 3 chunks: rank 2 dies after 4 sends (its first part and one chunk
/// forwarded); no survivor waits out the 60 s timeout: each fails promptly, one of them naming
/// rank 2, or (a rank whose inputs were all out before the death) finishes its part and fails
/// at its next operation.
fn assert_death_mid_reduce_scatter(backend: &str, results: Vec<(crate::Result<()>, Duration, String)>) {
    for (rank, (r, took, later)) in results.iter().enumerate() {
        if rank == 2 {
            assert!(r.as_ref().unwrap_err().to_string().contains("died"));
            continue;
        }
        assert!(*took < Duration::from_secs(10), "{backend} rank {rank} took {took:?}: {r:?}");
        match r {
            Err(err) => {
                assert!(later.contains("down after an earlier failure"), "{backend} rank {rank}: later op: {later}");
                eprintln!("{backend} rank {rank} after {took:?}: {err}");
            }
            // Rank 1 reads only from rank 0 and its sends to rank 2 may all have been taken
            // before the death, so it can finish its part; its next operation must fail.
            Ok(()) => {
                assert!(rank != 3, "{backend}: rank 3 reads from the dead rank 2 and cannot finish");
                assert!(!later.is_empty(), "{backend} rank {rank}: an operation after the death succeeded");
                eprintln!("{backend} rank {rank} finished its part; the next operation: {later}");
            }
        }
    }
    // Which survivor notices first is a race (rank 3 may see rank 0 go, failing on rank 1's
    // news, before its own read from rank 2 fails), but the first failure anywhere is at a link
    // to rank 2, so some survivor names it.
    let names_the_dead = results
        .iter()
        .enumerate()
        .any(|(rank, (r, _, _))| rank != 2 && r.as_ref().err().is_some_and(|e| e.to_string().contains("rank 2")));
    assert!(names_the_dead, "{backend}: no survivor names the dead rank 2");
}

/// The backends' test hook, for the death test.
trait DiesMidReduceScatter: Collective {
    fn reduce_scatter_then_die(&mut self, data: &mut [f32], parts: &Parts, sends: usize) -> crate::Result<()>;
}
impl DiesMidReduceScatter for LocalCollective {
    fn reduce_scatter_then_die(&mut self, data: &mut [f32], parts: &Parts, sends: usize) -> crate::Result<()> {
        LocalCollective::reduce_scatter_then_die(self, data, parts, sends)
    }
}
impl DiesMidReduceScatter for TcpCollective {
    fn reduce_scatter_then_die(&mut self, data: &mut [f32], parts: &Parts, sends: usize) -> crate::Result<()> {
        TcpCollective::reduce_scatter_then_die(self, data, parts, sends)
    }
}

fn die_mid_reduce_scatter<C: DiesMidReduceScatter>(c: &mut C) -> (crate::Result<()>, Duration, String) {
    let world = c.world_size();
    let len = world * 3 * ring::CHUNK_ELEMS;
    let parts = Parts::even(len, world);
    let mut d = vec![1.0f32; len];
    let started = Instant::now();
    let r = if c.rank() == 2 {
        c.reduce_scatter_then_die(&mut d, &parts, 4)
    } else {
        c.reduce_scatter_sum_parts(&mut d, &parts)
    };
    let took = started.elapsed();
    let later = c.all_gather(&mut [0.0; 8]).map(|_| String::new()).unwrap_or_else(|e| e.to_string());
    (r, took, later)
}

#[test]
fn a_peer_dying_mid_reduce_scatter_is_a_prompt_error_on_local_and_tcp() {
    let (world, timeout) = (4, Duration::from_secs(60));
    let local = on_ranks(LocalCollective::group(world, timeout), die_mid_reduce_scatter);
    assert_death_mid_reduce_scatter("local", local);
    let handles: Vec<_> = tcp_configs(world, "secret", timeout)
        .into_iter()
        .map(|(cfg, l)| std::thread::spawn(move || TcpCollective::connect_with(&cfg, l).unwrap()))
        .collect();
    let group: Vec<TcpCollective> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let tcp = on_ranks(group, die_mid_reduce_scatter);
    assert_death_mid_reduce_scatter("tcp", tcp);
}

fn disagree_on_parts(c: &mut dyn Collective) -> (std::result::Result<(), String>, Duration) {
    let len = 1000;
    let parts = if c.rank() == 0 { Parts::even(len, 2) } else { Parts::from_lens(&[100, len - 100]) };
    let started = Instant::now();
    let r = c.reduce_scatter_sum_parts(&mut vec![1.0; len], &parts).map_err(|e| e.to_string());
    (r, started.elapsed())
}

#[test]
fn ranks_that_disagree_on_the_partition_fail_instead_of_hanging() {
    let local = on_ranks(LocalCollective::group(2, Duration::from_secs(30)), |c| disagree_on_parts(c));
    let tcp = on_ranks(tcp_group(2), |c| disagree_on_parts(c));
    for (backend, out) in [("local", local), ("tcp", tcp)] {
        let errs: Vec<String> = out.iter().map(|(r, _)| r.clone().expect_err("must fail")).collect();
        assert!(errs.iter().any(|e| e.contains("ranks disagree on the buffer")), "{backend}: {errs:?}");
        assert!(out.iter().all(|(_, t)| *t < Duration::from_secs(10)), "{backend}: {out:?}");
    }
}

#[test]
fn one_float_sums_in_rank_order_and_a_gather_of_scalars_hands_out_the_partial_norms() {
    for world in 2usize..=5 {
        let data = inputs(world, 1, 40 + world as u64);
        let in_rank_order = data[1..].iter().fold(data[0][0], |acc, d| acc + d[0]);
        for got in all_reduce_on(LocalCollective::group(world, Duration::from_secs(10)), &data) {
            assert_eq!(got[0].to_bits(), in_rank_order.to_bits(), "world {world}");
        }
        let scalars = data.clone();
        let gathered = on_ranks(LocalCollective::group(world, Duration::from_secs(10)), move |c| {
            let mut all = vec![0.0f32; c.world_size()];
            let parts = Parts::from_lens(&vec![1; c.world_size()]);
            c.all_gather_from(&scalars[c.rank()], &parts, &mut all).unwrap();
            all
        });
        for all in gathered {
            assert_eq!(bits(&all), bits(&data.iter().map(|d| d[0]).collect::<Vec<_>>()), "world {world}");
        }
    }
}

/// A peer's frame header is the only thing the reader believes before reading the frame: one
/// longer than a ring chunk (here 4 G values, 16 GiB) is refused before anything is allocated.
#[test]
fn a_frame_longer_than_a_chunk_is_refused_before_it_is_allocated() {
    use std::io::Write;
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let mut peer = std::net::TcpStream::connect(listener.local_addr().unwrap()).unwrap();
    let (stream, _) = listener.accept().unwrap();
    let (frames, arrived) = std::sync::mpsc::channel();
    let (_recycle, recycled) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || super::tcp::reader_loop(stream, frames, recycled, "rank 1".into()));
    peer.write_all(&u32::MAX.to_le_bytes()).unwrap();
    let msg = arrived.recv_timeout(Duration::from_secs(10)).expect("the reader answers").expect_err("refused");
    assert!(msg.contains("receiving from rank 1") && msg.contains("over the 262144 of a ring chunk"), "{msg}");
    reader.join().unwrap();
}

/// Strangers reach a rank's ring port before its predecessor does: one connects and says
/// nothing, one drips a plausible hello a byte every 300 ms (longer than the 5 s hello deadline
/// in all). Their hellos are read on their own threads, so the ring forms as fast as without
/// them, both are dropped at the deadline, and the sum is right.
#[test]
fn a_silent_stranger_and_a_dripping_one_neither_delay_nor_break_the_ring() {
    use std::io::{Read, Write};
    let cfgs = tcp_configs(2, "secret", Duration::from_secs(30));
    let port = cfgs[0].1.local_addr().unwrap();
    let mut silent = std::net::TcpStream::connect(port).unwrap();
    let mut dripper = std::net::TcpStream::connect(port).unwrap();
    let drip = std::thread::spawn(move || {
        let mut hello = b"HYWR".to_vec();
        for v in [2u32, 1, 2] {
            hello.extend_from_slice(&v.to_le_bytes());
        }
        hello.extend_from_slice(&[0; 8]);
        hello.extend_from_slice(&6u32.to_le_bytes());
        hello.extend_from_slice(b"secret");
        let started = Instant::now();
        for b in hello {
            if dripper.write_all(&[b]).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(300));
        }
        // How long it was kept: until its writes failed, or it ran out of bytes.
        (started.elapsed(), dripper)
    });
    std::thread::sleep(Duration::from_millis(100));

    let started = Instant::now();
    let group: Vec<TcpCollective> = cfgs
        .into_iter()
        .map(|(cfg, l)| std::thread::spawn(move || TcpCollective::connect_with(&cfg, l)))
        .collect::<Vec<_>>()
        .into_iter()
        .map(|h| h.join().unwrap().expect("the ring forms despite the strangers"))
        .collect();
    let formed = started.elapsed();
    assert!(formed < Duration::from_secs(2), "the ring took {formed:?} to form");
    let data = vec![vec![1.0f32; 1000], vec![2.0f32; 1000]];
    for got in all_reduce_on(group, &data) {
        assert!(got.iter().all(|&v| v == 3.0), "wrong sum: {:?}", &got[..4]);
    }

    // Both strangers were dropped at their hello deadline (EOF here), not kept for the 30 s.
    silent.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
    let dropped = silent.read(&mut [0u8; 64]);
    assert!(matches!(dropped, Ok(0) | Err(_)), "the silent stranger got {dropped:?}");
    assert!(started.elapsed() < Duration::from_secs(8), "the silent stranger was kept {:?}", started.elapsed());
    let (kept, mut dripper) = drip.join().unwrap();
    dripper.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    assert!(matches!(dripper.read(&mut [0u8; 64]), Ok(0) | Err(_)), "the dripper got a verdict");
    assert!(kept < Duration::from_secs(9), "the dripper was kept {kept:?}");
}

/// A successor that accepts the connection and never answers the hello: the error says it
/// timed out and names the rank, instead of "Resource temporarily unavailable (os error 11)".
#[test]
fn a_successor_that_never_answers_is_a_timeout_naming_it() {
    let mut cfgs = tcp_configs(2, "secret", Duration::from_millis(800));
    let (cfg, listener) = cfgs.remove(0);
    // Rank 1's port accepts (the kernel does) but nobody reads or answers.
    let _mute = cfgs.remove(0);
    let started = Instant::now();
    let err = TcpCollective::connect_with(&cfg, listener).map(|_| ()).expect_err("no ring without rank 1").to_string();
    assert!(err.contains("rank 1 (127.0.0.1:") && err.contains("timed out"), "{err}");
    assert!(!err.contains("os error"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5), "took {:?}", started.elapsed());
}

/// The sharded exchange kept in tensors (what a cuda rank on NCCL runs; here its buckets are
/// staged through host memory) gives the host path's shard, update and gathered parameters bit
/// for bit, and its norm (summed in f32 on the device) to f32 rounding; every rank ends with the
/// same parameters. Buckets of 4 and 6 cut parameters across buckets and leave some ranks an
/// empty part of the last bucket.
#[test]
fn the_exchange_in_tensors_equals_the_host_path_bit_for_bit() {
    use crate::collective::ddp::{
        FlatLayout, Reduced, Slice, all_gather_parameters, exchange_gradients, exchange_in_tensors,
    };
    use crate::model::params::{DiskLayout, ParamSpec, ParamTable, float_tensor, tensor_to_vec};
    use crate::optim::ShardedAdamW;
    type B = burn::backend::NdArray<f32>;
    let sizes = [5usize, 1, 13, 7, 2, 9];
    for world in [2, 3, 4] {
        for bucket in [4usize, 6, 64] {
            let results = on_ranks(LocalCollective::group(world, Duration::from_secs(20)), move |c| {
                let device = Default::default();
                let rank = c.rank();
                let layout = FlatLayout::new(&sizes, bucket, world);
                let specs = sizes.iter().enumerate().map(|(i, &n)| ParamSpec {
                    name: format!("p{i}"),
                    shape: vec![n],
                    id: burn::module::ParamId::new(),
                    layout: DiskLayout::Same,
                    decay: i % 2 == 0,
                });
                let table = ParamTable { specs: specs.collect() };
                let tensors_of = |seed: u64, who: usize| -> Vec<burn::tensor::Tensor<B, 1>> {
                    let each = sizes.iter().enumerate();
                    each.map(|(i, &n)| float_tensor(inputs(world, n, seed + i as u64).swap_remove(who), [n], &device))
                        .collect()
                };
                let params = tensors_of(7, 0);
                let mut out = Vec::new();
                for in_tensors in [false, true] {
                    let grads = tensors_of(100, rank);
                    let reduced = if in_tensors {
                        exchange_in_tensors(c, &layout, grads)
                    } else {
                        exchange_gradients(c, &layout, 2, grads, &device)
                    };
                    let reduced = reduced.unwrap();
                    let norm = reduced.squared_norm().unwrap();
                    let Reduced::Shard(shard) = reduced.values else {
                        panic!("a sharded exchange gave the full gradient")
                    };
                    assert_eq!(matches!(shard, Slice::Tensor(_)), in_tensors);
                    let mut optim = ShardedAdamW::<B>::new(&Default::default(), &table, &layout, rank, &device);
                    let mine = optim.update(&params, &shard, 0.5, 1e-2, &device);
                    assert_eq!(matches!(mine, Slice::Tensor(_)), in_tensors);
                    let shard = shard.into_vec();
                    let updated = all_gather_parameters(c, &layout, mine, &device).unwrap();
                    out.push((
                        norm,
                        shard,
                        updated.into_iter().map(tensor_to_vec).map(|v| bits(&v)).collect::<Vec<_>>(),
                    ));
                }
                out
            });
            for (rank, r) in results.iter().enumerate() {
                let ((host_norm, host_shard, host_params), (norm, shard, params)) = (&r[0], &r[1]);
                let at = format!("world {world}, bucket {bucket}, rank {rank}");
                assert_eq!(bits(host_shard), bits(shard), "{at}: shard");
                assert_eq!(host_params, params, "{at}: gathered parameters");
                assert_eq!(params, &results[0][1].2, "{at}: parameters differ from rank 0's");
                assert!((host_norm - norm).abs() <= 1e-6 * host_norm, "{at}: norm² {host_norm} vs {norm}");
                assert!(params.iter().zip(&sizes).all(|(p, &n)| p.len() == n), "{at}");
            }
        }
    }
}
