//! Criterion benches of the core's batch functions (N items, one thread and rayon's pool).

use abot_kinematics::parallel::set_parallelism;
use abot_kinematics::rotation::{convert, Repr};
use abot_kinematics::{delta_eef, Chain, Frame, Mode, Urdf};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::hint::black_box;

const N: usize = 1_000_000;

/// A deterministic pseudo-random stream in [-1, 1) (no RNG crate needed).
fn values(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

fn threads(c: &mut Criterion, name: &str, n: usize, f: &dyn Fn()) {
    let mut g = c.benchmark_group(name);
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(10);
    for par in [false, true] {
        set_parallelism(par);
        g.bench_function(
            BenchmarkId::from_parameter(if par { "pool" } else { "1 thread" }),
            |b| b.iter(f),
        );
    }
    set_parallelism(true);
    g.finish();
}

fn rotations(c: &mut Criterion) {
    let q = values(4 * N, 1);
    threads(c, "quat_to_rotvec", N, &|| {
        black_box(convert("q", black_box(&q), Repr::QuatXyzw, Repr::Rotvec).unwrap());
    });
    let r = convert("q", &q, Repr::QuatXyzw, Repr::Rotvec).unwrap();
    threads(c, "rotvec_to_quat", N, &|| {
        black_box(convert("r", black_box(&r), Repr::Rotvec, Repr::QuatXyzw).unwrap());
    });
    let m = convert("r", &r, Repr::Rotvec, Repr::Matrix).unwrap();
    threads(c, "matrix_to_rotvec", N, &|| {
        black_box(convert("m", black_box(&m), Repr::Matrix, Repr::Rotvec).unwrap());
    });
}

fn deltas(c: &mut Criterion) {
    let pos = values(3 * (N + 1), 2);
    let q = values(4 * (N + 1), 3);
    threads(c, "delta_eef_quat", N, &|| {
        black_box(delta_eef(&pos, &q, 1, N + 1, Repr::QuatXyzw, Frame::Ee, Mode::Step).unwrap());
    });
}

fn fk(c: &mut Criterion) {
    let path = std::env::var("ABOT_PANDA_URDF").ok().or_else(|| {
        let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fuzz/corpus/urdf_parse/panda.urdf");
        here.exists().then(|| here.display().to_string())
    });
    let Some(path) = path else { return };
    let urdf = Urdf::from_file(std::path::Path::new(&path)).unwrap();
    let chain = Chain::new(&urdf, "panda_link0", "panda_hand", None).unwrap();
    let q = values(7 * N, 4);
    threads(c, "fk_panda", N, &|| {
        black_box(chain.fk(black_box(&q), N).unwrap());
    });
}

criterion_group!(benches, rotations, deltas, fk);
criterion_main!(benches);
