//! Mutation fuzzing of every reader that parses bytes from outside the process: the raw clip and
//! the raw index, the tokenized shard and the dataset index, the checkpoint manifest, state and
//! model files, and the TCP ring's frames. Each target starts from valid inputs made by the real
//! writers and feeds deterministic mutants (a seeded xorshift: bit flips, byte inserts and
//! deletes, truncation, splices, length fields and JSON numbers overwritten with huge, negative
//! or non-finite values) to the real parsing entry point. An error is the expected answer; a
//! panic, or one allocation above `ALLOCATION_BOUND`, fails the test, and the input that caused
//! it is written to `$HYWORLD_FUZZ_OUT` (default: the system temp dir) to be replayed.
//!
//! `HYWORLD_FUZZ_ITERS` sets the inputs per target (default `DEFAULT_ITERS`, seconds in all, so
//! that the suite stays quick); `HYWORLD_FUZZ_SEED` changes the mutation stream. A long run:
//! `HYWORLD_FUZZ_ITERS=1000000 cargo test --release --test fuzz -- --nocapture` (each target
//! prints its input count, how many the reader accepted, and its time).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::io::Cursor;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Once;
use std::time::Instant;

use trainer::checkpoint::{self, CheckpointData, CommitInfo, MANIFEST, ShardData, TrainerState};
use trainer::collective::tcp::{read_frame, write_frame};
use trainer::config::Stage;
use trainer::data::raw::{RAW_INDEX_FORMAT, RawIndex, read_raw};
use trainer::data::shards::{self, DatasetIndex, INDEX_FILE, Sample, ShardEntry, TokenDataset};
use trainer::model::params::HostTensor;
use trainer::sim::clip::{AGENT_CROSSING, Clip, EgoBox};
use trainer::sim::pdms;
use trainer::sim::scene::scene_at;
use trainer::sim::world::{WorldConfig, synth_clip};
use trainer::storage::{Storage, sha256_hex};
use trainer::tensorfile::{NamedTensor, TensorFile, write_tensors};
use trainer::tokenize::vocab::VocabLayout;

/// Inputs per target when `HYWORLD_FUZZ_ITERS` is unset.
const DEFAULT_ITERS: u64 = 20_000;
/// No single allocation while parsing a mutant may exceed this. The seeds are a few KiB to a
/// few hundred KiB and the largest legitimate buffer is one ring frame (1 MiB), so anything
/// this large was sized by a field of the input, not by its bytes.
const ALLOCATION_BOUND: usize = 64 << 20;
/// Above this the allocator refuses outright (the process then aborts, having written the
/// input first): a reader asking for gigabytes would otherwise take the machine's memory.
const ALLOCATION_REFUSED: usize = 1 << 30;

// ---------------------------------------------------------------------------------------------
// The allocator: the system one, recording the largest single request on the fuzzing thread.

struct BoundedAllocator;

thread_local! {
    /// Whether this thread is inside a fuzzed call.
    static ARMED: Cell<bool> = const { Cell::new(false) };
    /// The largest single allocation since the last reset.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    /// The input being parsed, written out if the allocator must refuse a request.
    static CURRENT: RefCell<Option<(PathBuf, Vec<u8>)>> = const { RefCell::new(None) };
}

/// Records `size`; true when it must be refused.
fn note_allocation(size: usize) -> bool {
    let armed = ARMED.try_with(Cell::get).unwrap_or(false);
    if !armed {
        return false;
    }
    let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    if size <= ALLOCATION_REFUSED {
        return false;
    }
    // Disarmed first, so that writing the input allocates through the plain path.
    let _ = ARMED.try_with(|a| a.set(false));
    let _ = CURRENT.try_with(|c| {
        if let Ok(current) = c.try_borrow()
            && let Some((path, bytes)) = current.as_ref()
        {
            let _ = std::fs::write(path, bytes);
            eprintln!("fuzz: a request for {size} bytes was refused; the input is {}", path.display());
        }
    });
    true
}

unsafe impl GlobalAlloc for BoundedAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if note_allocation(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if note_allocation(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if note_allocation(new_size) {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: BoundedAllocator = BoundedAllocator;

// ---------------------------------------------------------------------------------------------
// Mutations.

/// xorshift64*: a fixed stream per (target, seed), so a failure replays from the iteration count.
struct XorShift(u64);

impl XorShift {
    fn new(seed: u64) -> Self {
        XorShift(seed.max(1))
    }
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next() % n as u64) as usize }
    }
    fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

/// Integers that break size arithmetic: zero, one, the edges of u32/i32/u64/i64, and powers
/// of two that multiply past 2^64 in a product of a few of them.
const INTERESTING: [u64; 14] = [
    0,
    1,
    3,
    0x7f,
    0xff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    1 << 32,
    1 << 40,
    1 << 62,
    i64::MAX as u64,
    u64::MAX,
];

/// Texts written over a number in JSON (or in safetensors' header, which is JSON).
const NUMBER_TEXTS: [&str; 16] = [
    "0",
    "-1",
    "1e308",
    "-1e308",
    "NaN",
    "1.5",
    "-0",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "340282366920938463463374607431768211456",
    "null",
    "[]",
    "\"7\"",
];

/// A byte position, half the time in the first KiB (where the headers and length fields are).
fn position(rng: &mut XorShift, len: usize) -> usize {
    if rng.chance(2) { rng.below(len.min(1024) + 1) } else { rng.below(len + 1) }
}

fn mutate_once(rng: &mut XorShift, data: &mut Vec<u8>, corpus: &[Vec<u8>]) {
    let len = data.len();
    match rng.below(12) {
        0 if len > 0 => {
            let i = position(rng, len - 1);
            data[i] ^= 1 << rng.below(8);
        }
        1 if len > 0 => {
            let i = position(rng, len - 1);
            data[i] = [0u8, 0xff, 0x7f, 0x80, b'0', b'9', b'-', b'"', b'{', b'['][rng.below(10)];
        }
        2 => {
            let i = position(rng, len);
            let n = 1 + rng.below(16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            data.splice(i..i, bytes);
        }
        3 if len > 0 => {
            let i = position(rng, len - 1);
            let n = (1 + rng.below(64)).min(len - i);
            data.drain(i..i + n);
        }
        4 => data.truncate(position(rng, len)),
        5 => {
            // Splice a piece of another input (or this one) in, replacing a piece of this one.
            let other = &corpus[rng.below(corpus.len())];
            if !other.is_empty() {
                let from = rng.below(other.len());
                let n = (1 + rng.below(256)).min(other.len() - from);
                let at = position(rng, len);
                let cut = rng.below(n + 1).min(len - at);
                data.splice(at..at + cut, other[from..from + n].iter().copied());
            }
        }
        6 if len >= 8 => {
            // A u64 length field; position 0 is safetensors' header length.
            let i = if rng.chance(4) { 0 } else { position(rng, len - 8) };
            let v = INTERESTING[rng.below(INTERESTING.len())].wrapping_add(rng.below(3) as u64).wrapping_sub(1);
            data[i..i + 8].copy_from_slice(&v.to_le_bytes());
        }
        7 if len >= 4 => {
            // A u32 length field (the ring's frame headers).
            let i = position(rng, len - 4);
            let v = INTERESTING[rng.below(INTERESTING.len())] as u32;
            data[i..i + 4].copy_from_slice(&v.to_le_bytes());
        }
        8 | 9 => {
            // A JSON number (a run of digits) replaced by an extreme value or another type.
            let start = position(rng, len);
            if let Some(offset) = data[start..].iter().position(u8::is_ascii_digit) {
                let a = start + offset;
                let a = if a > 0 && data[a - 1] == b'-' { a - 1 } else { a };
                let b = a + 1 + data[a + 1..].iter().take_while(|c| c.is_ascii_digit() || **c == b'.').count();
                let text = NUMBER_TEXTS[rng.below(NUMBER_TEXTS.len())];
                data.splice(a..b, text.bytes());
            }
        }
        10 if len > 0 => {
            // Repeat a piece (array elements duplicated, a header that runs on).
            let i = position(rng, len - 1);
            let n = (1 + rng.below(128)).min(len - i);
            let piece: Vec<u8> = data[i..i + n].to_vec();
            for _ in 0..1 + rng.below(4) {
                data.splice(i..i, piece.iter().copied());
            }
        }
        _ => {
            // Overwrite a few bytes with random ones.
            if len > 0 {
                let i = position(rng, len - 1);
                for b in data.iter_mut().skip(i).take(1 + rng.below(8)) {
                    *b = rng.next() as u8;
                }
            }
        }
    }
}

/// A mutant of a corpus entry, with the entry's index: usually one to four mutations,
/// sometimes many.
fn mutant(rng: &mut XorShift, corpus: &[Vec<u8>]) -> (usize, Vec<u8>) {
    let origin = rng.below(corpus.len());
    let mut data = corpus[origin].clone();
    let rounds = if rng.chance(8) { 1 + rng.below(32) } else { 1 + rng.below(4) };
    for _ in 0..rounds {
        mutate_once(rng, &mut data, corpus);
    }
    (origin, data)
}

// ---------------------------------------------------------------------------------------------
// The loop.

/// What a run of one target found.
struct Findings {
    inputs: u64,
    /// Inputs the reader accepted (mutants that are still valid, or whose change it ignores).
    accepted: u64,
    panics: Vec<String>,
    over_bound: Vec<String>,
    largest: usize,
}

fn out_dir() -> PathBuf {
    let dir = std::env::var_os("HYWORLD_FUZZ_OUT")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("hyworld-fuzz"));
    std::fs::create_dir_all(&dir).expect("fuzz output directory");
    dir
}

fn iterations() -> u64 {
    std::env::var("HYWORLD_FUZZ_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_ITERS)
}

thread_local! {
    /// The message of the last panic on this thread while fuzzing.
    static PANIC_MESSAGE: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Panics inside fuzzed calls are recorded, not printed (a run may hit thousands); every other
/// panic goes to the default hook.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if ARMED.try_with(Cell::get).unwrap_or(false) {
                let location = info.location().map(|l| l.to_string()).unwrap_or_default();
                let payload = info
                    .payload()
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| info.payload().downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                let _ = PANIC_MESSAGE.try_with(|m| *m.borrow_mut() = Some(format!("{payload} at {location}")));
            } else {
                default(info);
            }
        }));
    });
}

/// FNV-1a, to give every target its own mutation stream.
fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Feed the seeds and then mutants of `corpus`, `iterations()` inputs in all, to `parse` (which
/// also gets the index of the corpus entry the input came from, and says whether the reader
/// accepted the input); panics and over-bound allocations are counted and their inputs written
/// to the output directory.
fn fuzz(name: &str, corpus: Vec<Vec<u8>>, parse: impl Fn(usize, &[u8]) -> bool) -> Findings {
    install_panic_hook();
    let seed = std::env::var("HYWORLD_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0x5eed_u64);
    let mut rng = XorShift::new(seed ^ fnv1a(name));
    let dir = out_dir();
    let iters = iterations();
    let started = Instant::now();
    let mut findings = Findings { inputs: 0, accepted: 0, panics: Vec::new(), over_bound: Vec::new(), largest: 0 };
    // The seeds themselves first: a valid input must parse without tripping anything either.
    for i in 0..iters as usize {
        let (origin, input) = if i < corpus.len() { (i, corpus[i].clone()) } else { mutant(&mut rng, &corpus) };
        let path = dir.join(format!("{name}-{seed}-{i}.bin"));
        CURRENT.with(|c| *c.borrow_mut() = Some((path.clone(), input.clone())));
        LARGEST.with(|l| l.set(0));
        ARMED.with(|a| a.set(true));
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| parse(origin, &input)));
        ARMED.with(|a| a.set(false));
        let largest = LARGEST.with(Cell::get);
        findings.largest = findings.largest.max(largest);
        findings.inputs += 1;
        findings.accepted += matches!(result, Ok(true)) as u64;
        if result.is_err() {
            let message = PANIC_MESSAGE.with(|m| m.borrow_mut().take()).unwrap_or_default();
            std::fs::write(&path, &input).expect("write the panicking input");
            findings.panics.push(format!("{}: {message}", path.display()));
        } else if largest > ALLOCATION_BOUND {
            std::fs::write(&path, &input).expect("write the input");
            findings.over_bound.push(format!("{}: one allocation of {largest} bytes", path.display()));
        }
    }
    CURRENT.with(|c| *c.borrow_mut() = None);
    eprintln!(
        "fuzz {name}: {} inputs ({} accepted) in {:.1} s, {} panics, {} over the allocation bound, largest \
         allocation {} bytes",
        findings.inputs,
        findings.accepted,
        started.elapsed().as_secs_f64(),
        findings.panics.len(),
        findings.over_bound.len(),
        findings.largest
    );
    findings
}

fn assert_clean(name: &str, findings: Findings) {
    let show = |v: &[String]| v.iter().take(10).cloned().collect::<Vec<_>>().join("\n  ");
    assert!(
        findings.panics.is_empty() && findings.over_bound.is_empty(),
        "fuzz {name}: {} panics, {} over-bound allocations in {} inputs:\n  {}\n  {}",
        findings.panics.len(),
        findings.over_bound.len(),
        findings.inputs,
        show(&findings.panics),
        show(&findings.over_bound)
    );
}

fn memory_storage() -> Storage {
    Storage::open("memory:///").expect("memory store")
}

// ---------------------------------------------------------------------------------------------
// Seeds, from the real writers.

/// Clips of the procedural world, small images so that mutations mostly land in the header and
/// the geometry rather than in pixels; one of them also as a v1 file, and one with every
/// optional part a converted clip may have.
fn clip_seeds() -> Vec<Vec<u8>> {
    let world = WorldConfig { height: 8, width: 8, seconds: 3.0, ..WorldConfig::default() };
    let clips: Vec<Clip> = (0..4).map(|s| synth_clip(&world, s, &format!("c{s}"))).collect();
    let mut seeds: Vec<Vec<u8>> = clips.iter().map(|c| c.to_safetensors().expect("clip")).collect();
    seeds.push(as_v1(&seeds[0]));
    // And one with the optional parts: agents that enter or leave, a crossing agent, an ego box.
    let mut converted = clips.into_iter().find(|c| c.num_agents >= 2).expect("a clip with agents");
    for (i, present) in converted.agents_present.iter_mut().enumerate() {
        *present = i % 3 != 1;
    }
    converted.agent_kinds[1] = AGENT_CROSSING;
    converted.ego = EgoBox { length: 4.9, width: 2.05, rear_axle_to_centre: 1.45 };
    seeds.push(converted.to_safetensors().expect("converted clip"));
    seeds
}

/// A v2 clip file rewritten in the v1 layout (no v2 tensors, the v1 tag).
fn as_v1(bytes: &[u8]) -> Vec<u8> {
    // Through `write_tensors` (metadata in key order), so that the seed, and with it the whole
    // mutation stream, is the same in every run; `safetensors::serialize` orders a HashMap.
    let file = TensorFile::parse(bytes, "seed").unwrap();
    let mut metadata = file.metadata().clone();
    metadata.insert("format".into(), "hyworld-raw-clip-v1".into());
    metadata.remove("oncoming_lanes");
    let v2_only = ["agent_kinds", "junctions", "junction_turns", "road_strips"];
    let tensors: Vec<NamedTensor> = file
        .names()
        .into_iter()
        .filter(|name| !v2_only.contains(&name.as_str()))
        .map(|name| match file.u8(&name) {
            Ok((shape, values)) => NamedTensor::u8(name, shape, values),
            Err(_) => {
                let (shape, values) = file.f32(&name).unwrap();
                NamedTensor::f32(name, shape, values)
            }
        })
        .collect();
    write_tensors(&tensors, &metadata).unwrap()
}

fn shard_index(samples: usize) -> DatasetIndex {
    DatasetIndex {
        format: shards::FORMAT.into(),
        seq_len: 12,
        latent_shape: [2, 1, 1, 2],
        vocab: VocabLayout { specials: 8, language: 8, visual: 8, action: 8 },
        history_steps: 2,
        future_steps: 3,
        num_samples: samples,
        shards: Vec::new(),
        tokenizer_file: "tokenizer.json".into(),
        vq_codebook_file: "vq_codebook.safetensors".into(),
        source: "memory:///raw".into(),
        latent_file: None,
    }
}

fn samples(index: &DatasetIndex, n: usize, with_origin: bool) -> Vec<Sample> {
    (0..n)
        .map(|i| Sample {
            input_ids: (0..index.seq_len).map(|t| ((i + t) % 32) as u32).collect(),
            modality: (0..index.seq_len).map(|t| (t % 4) as u8).collect(),
            q_pos: 5,
            length: 10,
            z2: (0..index.latent_dim()).map(|z| z as f32 * 0.5 - i as f32).collect(),
            history: vec![[1.0, 0.1, 0.01]; index.history_steps],
            future: vec![[2.0, -0.1, 0.02]; index.future_steps],
            future_poses: vec![[2.0, -0.1, 0.02]; index.future_steps],
            command: (i % 4) as u8,
            origin: with_origin.then_some((i as u32, 2 * i as u32)),
        })
        .collect()
}

fn host(name: &str, shape: Vec<usize>) -> HostTensor {
    let n = shape.iter().product();
    HostTensor { name: name.into(), shape, data: (0..n).map(|i| i as f32 * 0.25).collect() }
}

const CONFIG_TOML: &str = "[job]\nname = \"fuzz\"\n";

fn state(step: u64, rank: usize, world: usize) -> TrainerState {
    TrainerState {
        step,
        sampler_position: 96,
        rng: [1, 2, 3, u64::MAX],
        rank,
        world_size: world,
        last_loss: Some(BTreeMap::from([("loss".to_string(), 2.5), ("ce".to_string(), 1.25)])),
    }
}

/// A committed checkpoint of a world of one (through `checkpoint::save`) and one of two ranks
/// (through `save_shard` and `commit`), in one memory store; returns the store and both
/// checkpoint directories.
fn checkpoints() -> (Storage, Vec<Storage>) {
    let base = memory_storage();
    let model = vec![host("model.embed.weight", vec![4, 3]), host("model.norm.weight", vec![3])];
    let optimizer =
        vec![host("exp_avg.model.embed.weight", vec![4, 3]), host("exp_avg_sq.model.embed.weight", vec![4, 3])];
    let data = CheckpointData {
        job: "one".into(),
        model: model.clone(),
        model_config_json: "{\"d_model\": 3}".into(),
        optimizer: optimizer.clone(),
        optimizer_step: 7,
        states: vec![state(7, 0, 1)],
        config_toml: CONFIG_TOML.into(),
        config_hash: sha256_hex(CONFIG_TOML.as_bytes()),
        stage: Some(Stage::Pretrain),
    };
    checkpoint::save(&base, 7, &data).expect("save");
    let mut files = Vec::new();
    for rank in 0..2 {
        let shard = ShardData {
            job: "two".into(),
            rank,
            world: 2,
            model: vec![model[rank].clone()],
            model_config_json: "{\"d_model\": 3}".into(),
            optimizer: vec![optimizer[rank].clone()],
            optimizer_step: 9,
            state: state(9, rank, 2),
            config_toml: (rank == 0).then(|| CONFIG_TOML.to_string()),
        };
        files.extend(checkpoint::save_shard(&base, 9, &shard).expect("save shard"));
    }
    let info = CommitInfo {
        job: "two".into(),
        step: 9,
        world_size: 2,
        config_hash: sha256_hex(CONFIG_TOML.as_bytes()),
        stage: Stage::Cofinetune,
    };
    checkpoint::commit(&base, &info, files).expect("commit");
    let dirs = vec![checkpoint::checkpoint_dir(&base, "one", 7), checkpoint::checkpoint_dir(&base, "two", 9)];
    for dir in &dirs {
        checkpoint::verify(dir).expect("the seed checkpoints verify");
    }
    (base, dirs)
}

/// A seed checkpoint directory and its files as committed, to put back before each input.
struct SeedCheckpoint {
    dir: Storage,
    files: Vec<(String, Vec<u8>)>,
}

impl SeedCheckpoint {
    fn new(dir: Storage) -> Self {
        let manifest: checkpoint::CheckpointManifest = serde_json::from_slice(&dir.get(MANIFEST).unwrap()).unwrap();
        let mut files: Vec<(String, Vec<u8>)> =
            manifest.files.iter().map(|f| (f.name.clone(), dir.get(&f.name).unwrap())).collect();
        files.push((MANIFEST.to_string(), dir.get(MANIFEST).unwrap()));
        SeedCheckpoint { dir, files }
    }

    fn file(&self, name: &str) -> Vec<u8> {
        self.files.iter().find(|(n, _)| n == name).map(|(_, b)| b.clone()).expect("a seed file")
    }

    /// The committed checkpoint with `name` replaced by `bytes`; unless `name` is the manifest,
    /// the manifest re-records its size and checksum, so that the input reaches the file's
    /// parser instead of stopping at the checksum test.
    fn with(&self, name: &str, bytes: &[u8]) {
        for (n, b) in &self.files {
            if n != name && n != MANIFEST {
                self.dir.put(n, b.clone()).unwrap();
            }
        }
        self.dir.put(name, bytes.to_vec()).unwrap();
        if name != MANIFEST {
            let mut m: checkpoint::CheckpointManifest = serde_json::from_slice(&self.file(MANIFEST)).unwrap();
            for f in m.files.iter_mut().filter(|f| f.name == name) {
                f.size = bytes.len() as u64;
                f.sha256 = sha256_hex(bytes);
            }
            self.dir.put(MANIFEST, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
        }
    }

    /// Reads it every way the trainer does: verify, the whole load, the model only; true if
    /// all three accept it.
    fn read(&self) -> bool {
        let verified = checkpoint::verify(&self.dir).is_ok();
        let loaded = checkpoint::load_from(&self.dir).is_ok();
        checkpoint::load_model_from(&self.dir).is_ok() && verified && loaded
    }
}

// ---------------------------------------------------------------------------------------------
// Targets.

#[test]
fn raw_clip_reader_survives_mutated_clips() {
    let corpus = clip_seeds();
    for seed in &corpus {
        Clip::from_safetensors(seed, "seed").expect("the seed clips parse");
    }
    // 2 s of straight driving, scored in each clip that reads.
    let plan: Vec<[f64; 3]> = (1..=4).map(|i| [2.5 * i as f64, 0.0, 0.0]).collect();
    let findings = fuzz("raw-clip", corpus, |_, bytes| {
        let Ok(clip) = Clip::from_safetensors(bytes, "fuzz") else { return false };
        // What reads must also build a scene and score: the presence flags, kinds and ego box
        // the reader let through are used there.
        if let Ok(scene) = scene_at(&clip, 1, 4) {
            pdms::score(&scene, &plan, 5.0);
        }
        true
    });
    assert_clean("raw-clip", findings);
}

#[test]
fn raw_index_reader_survives_mutated_indexes() {
    let raw = memory_storage();
    let clips = clip_seeds();
    let names: Vec<String> = (0..2).map(|i| format!("clip-{i:06}.safetensors")).collect();
    for (name, bytes) in names.iter().zip(&clips) {
        raw.put(name, bytes.clone()).unwrap();
    }
    let index = RawIndex { format: RAW_INDEX_FORMAT.into(), clips: names };
    let corpus = vec![
        serde_json::to_vec_pretty(&index).unwrap(),
        serde_json::to_vec(&RawIndex { clips: index.clips[..1].to_vec(), ..index.clone() }).unwrap(),
    ];
    let mut quiet = |_: &str, _: usize, _: usize| {};
    raw.put(INDEX_FILE, corpus[0].clone()).unwrap();
    assert_eq!(read_raw(&raw, &mut quiet).expect("the seed index reads").len(), 2);
    let findings = fuzz("raw-index", corpus, |_, bytes| {
        raw.put(INDEX_FILE, bytes.to_vec()).unwrap();
        read_raw(&raw, &mut |_: &str, _: usize, _: usize| {}).is_ok()
    });
    assert_clean("raw-index", findings);
}

#[test]
fn shard_reader_survives_mutated_shards() {
    let index = shard_index(5);
    let corpus = vec![
        shards::write_shard(&samples(&index, 5, true), &index).unwrap(),
        shards::write_shard(&samples(&index, 2, false), &index).unwrap(),
        shards::write_shard(&[], &index).unwrap(),
    ];
    assert_eq!(shards::read_shard(&corpus[0], "seed", &index).expect("the seed shard reads").len(), 5);
    let findings = fuzz("shard", corpus, |_, bytes| shards::read_shard(bytes, "fuzz", &index).is_ok());
    assert_clean("shard", findings);
}

#[test]
fn dataset_index_reader_survives_mutated_indexes() {
    let storage = memory_storage();
    let mut index = shard_index(0);
    for (i, n) in [4usize, 3].into_iter().enumerate() {
        let bytes = shards::write_shard(&samples(&index, n, true), &index).unwrap();
        let file = format!("shard-{i:05}.safetensors");
        index.shards.push(ShardEntry { file: file.clone(), samples: n, sha256: sha256_hex(&bytes) });
        storage.put(&file, bytes).unwrap();
    }
    index.num_samples = 7;
    let corpus = vec![serde_json::to_vec_pretty(&index).unwrap(), serde_json::to_vec(&index).unwrap()];
    storage.put(INDEX_FILE, corpus[0].clone()).unwrap();
    let seed = TokenDataset::open(storage.clone()).expect("the seed dataset opens");
    assert!((0..seed.len()).all(|i| seed.get(i).is_ok()));
    let findings = fuzz("dataset-index", corpus, |_, bytes| {
        storage.put(INDEX_FILE, bytes.to_vec()).unwrap();
        let Ok(dataset) = TokenDataset::open(storage.clone()) else { return false };
        // Both shards, and the ends, through the mutated index's shapes and counts.
        let read = [0, 3, 4, dataset.len().saturating_sub(1)].map(|i| dataset.get(i).is_ok());
        let _ = dataset.get(dataset.len());
        read.iter().all(|&ok| ok)
    });
    assert_clean("dataset-index", findings);
}

#[test]
fn checkpoint_manifest_reader_survives_mutated_manifests() {
    let (_base, dirs) = checkpoints();
    let seeds: Vec<SeedCheckpoint> = dirs.into_iter().map(SeedCheckpoint::new).collect();
    let corpus: Vec<Vec<u8>> = seeds.iter().map(|s| s.file(MANIFEST)).collect();
    let findings = fuzz("checkpoint-manifest", corpus, |origin, bytes| {
        seeds[origin].with(MANIFEST, bytes);
        seeds[origin].read()
    });
    assert_clean("checkpoint-manifest", findings);
}

#[test]
fn checkpoint_state_reader_survives_mutated_state_files() {
    let (_base, dirs) = checkpoints();
    let seeds: Vec<SeedCheckpoint> = dirs.into_iter().map(SeedCheckpoint::new).collect();
    // Rank 0 of the world of one, rank 1 of the world of two.
    let names = [checkpoint::state_file(0), checkpoint::state_file(1)];
    let corpus = vec![seeds[0].file(&names[0]), seeds[1].file(&names[1])];
    let findings = fuzz("checkpoint-state", corpus, |origin, bytes| {
        seeds[origin].with(&names[origin], bytes);
        seeds[origin].read()
    });
    assert_clean("checkpoint-state", findings);
}

#[test]
fn checkpoint_model_and_optimizer_readers_survive_mutated_tensor_files() {
    let (_base, dirs) = checkpoints();
    let seed = SeedCheckpoint::new(dirs[0].clone());
    let names = [checkpoint::MODEL_FILE, checkpoint::OPTIMIZER_FILE];
    let corpus: Vec<Vec<u8>> = names.iter().map(|n| seed.file(n)).collect();
    let findings = fuzz("checkpoint-tensors", corpus, |origin, bytes| {
        seed.with(names[origin], bytes);
        seed.read()
    });
    assert_clean("checkpoint-tensors", findings);
}

#[test]
fn ring_frame_reader_survives_mutated_streams() {
    let stream = |chunks: &[Vec<f32>]| {
        let mut bytes = Vec::new();
        for c in chunks {
            write_frame(&mut bytes, c).unwrap();
        }
        bytes
    };
    let corpus = vec![
        stream(&[vec![1.0, -2.5, 3.25], vec![], vec![0.5; 17]]),
        stream(&[(0..300).map(|i| i as f32).collect()]),
        stream(&[vec![f32::MAX; 2], vec![-0.0; 5], vec![7.0]]),
    ];
    let mut back = Cursor::new(&corpus[0]);
    let first = read_frame(&mut back, Vec::new).expect("the seed frames read");
    assert_eq!(first, vec![1.0, -2.5, 3.25]);
    let findings = fuzz("ring-frame", corpus, |_, bytes| {
        let mut reader = Cursor::new(bytes);
        let mut spare = Vec::new();
        // Frame after frame until the stream ends or is refused, each into the last one's
        // buffer, as the reader thread does.
        let mut frames = 0;
        while let Ok(frame) = read_frame(&mut reader, || std::mem::take(&mut spare)) {
            spare = frame;
            frames += 1;
        }
        // Accepted: the whole stream read as frames.
        frames > 0 && reader.position() == bytes.len() as u64
    });
    assert_clean("ring-frame", findings);
}

#[test]
fn mutations_are_a_fixed_stream_per_seed() {
    let corpus = vec![b"{\"a\": 12, \"b\": [1, 2.5]}".to_vec()];
    let run = |seed| {
        let mut rng = XorShift::new(seed);
        (0..50).map(|_| mutant(&mut rng, &corpus).1).collect::<Vec<_>>()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
    // Each kind of mutation happens: something changes in most mutants.
    assert!(run(3).iter().filter(|m| **m != corpus[0]).count() > 40);
}
