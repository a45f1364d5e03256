//! Writes small ONNX models from Rust (hand-encoded protobuf), so the tests exercise the real
//! ONNX Runtime path without any file from the Python side:
//! - [`single_op`]: one elementwise node (Identity, Relu, Reciprocal ...) from `frame` to
//!   `heatmap`, any shape and names;
//! - [`table1`]: the paper's Table I network with fixed pseudo-random weights (the shape and
//!   cost of the real model, not its skill), for the allocation test and the benches.
#![allow(dead_code)]

fn varint(out: &mut Vec<u8>, mut v: u64) {
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return;
        }
        out.push(b | 0x80);
    }
}
fn key(out: &mut Vec<u8>, field: u32, wire: u32) {
    varint(out, ((field << 3) | wire) as u64);
}
fn int(out: &mut Vec<u8>, field: u32, v: i64) {
    key(out, field, 0);
    varint(out, v as u64);
}
fn bytes(out: &mut Vec<u8>, field: u32, b: &[u8]) {
    key(out, field, 2);
    varint(out, b.len() as u64);
    out.extend_from_slice(b);
}
fn string(out: &mut Vec<u8>, field: u32, s: &str) {
    bytes(out, field, s.as_bytes());
}

/// A dimension: a number, or a symbolic name (dynamic).
#[derive(Clone, Copy)]
pub enum Dim {
    N(i64),
    Sym(&'static str),
}

fn value_info(name: &str, dims: &[Dim]) -> Vec<u8> {
    let mut shape = Vec::new();
    for d in dims {
        let mut dim = Vec::new();
        match d {
            Dim::N(n) => int(&mut dim, 1, *n),
            Dim::Sym(s) => string(&mut dim, 2, s),
        }
        bytes(&mut shape, 1, &dim);
    }
    let mut tensor = Vec::new();
    int(&mut tensor, 1, 1); // FLOAT
    bytes(&mut tensor, 2, &shape);
    let mut ty = Vec::new();
    bytes(&mut ty, 1, &tensor);
    let mut vi = Vec::new();
    string(&mut vi, 1, name);
    bytes(&mut vi, 2, &ty);
    vi
}

enum Attr {
    Ints(&'static str, Vec<i64>),
    Int(&'static str, i64),
}

fn node(op: &str, inputs: &[&str], outputs: &[&str], attrs: &[Attr]) -> Vec<u8> {
    let mut n = Vec::new();
    for i in inputs {
        string(&mut n, 1, i);
    }
    for o in outputs {
        string(&mut n, 2, o);
    }
    string(&mut n, 3, &format!("{op}_{}", outputs[0]));
    string(&mut n, 4, op);
    for a in attrs {
        let mut ab = Vec::new();
        match a {
            Attr::Ints(name, v) => {
                string(&mut ab, 1, name);
                for x in v {
                    int(&mut ab, 8, *x);
                }
                int(&mut ab, 20, 7);
            }
            Attr::Int(name, v) => {
                string(&mut ab, 1, name);
                int(&mut ab, 3, *v);
                int(&mut ab, 20, 2);
            }
        }
        bytes(&mut n, 5, &ab);
    }
    n
}

fn initializer(name: &str, dims: &[i64], data: &[f32]) -> Vec<u8> {
    let mut t = Vec::new();
    for d in dims {
        int(&mut t, 1, *d);
    }
    int(&mut t, 2, 1);
    string(&mut t, 8, name);
    let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    bytes(&mut t, 9, &raw);
    t
}

fn model(nodes: Vec<Vec<u8>>, inits: Vec<Vec<u8>>, input: Vec<u8>, output: Vec<u8>) -> Vec<u8> {
    let mut g = Vec::new();
    for n in nodes {
        bytes(&mut g, 1, &n);
    }
    string(&mut g, 2, "follower_test");
    for i in inits {
        bytes(&mut g, 5, &i);
    }
    bytes(&mut g, 11, &input);
    bytes(&mut g, 12, &output);
    let mut m = Vec::new();
    int(&mut m, 1, 8); // IR version 8
    string(&mut m, 2, "follower-tests");
    bytes(&mut m, 7, &g);
    let mut opset = Vec::new();
    string(&mut opset, 1, "");
    int(&mut opset, 2, 17);
    bytes(&mut m, 8, &opset);
    m
}

/// `model` with a metadata entry (ModelProto.metadata_props, field 14) appended: protobuf
/// fields may come in any order, so appending is a valid encoding.
pub fn with_metadata(mut model: Vec<u8>, key: &str, value: &str) -> Vec<u8> {
    let mut e = Vec::new();
    string(&mut e, 1, key);
    string(&mut e, 2, value);
    bytes(&mut model, 14, &e);
    model
}

/// One elementwise op from `input` to `output`, both of shape `dims`.
pub fn single_op(op: &str, input: &str, output: &str, dims: &[Dim]) -> Vec<u8> {
    model(vec![node(op, &[input], &[output], &[])], vec![], value_info(input, dims), value_info(output, dims))
}

/// `frame` -> `heatmap`, [1, 1, h, w].
pub fn elementwise(op: &str, w: i64, h: i64) -> Vec<u8> {
    single_op(op, "frame", "heatmap", &[Dim::N(1), Dim::N(1), Dim::N(h), Dim::N(w)])
}

struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self, a: f32) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let u = (self.0 >> 40) as f32 / (1u64 << 24) as f32;
        (2.0 * u - 1.0) * a
    }
    fn weights(&mut self, n: usize, fan_in: usize) -> Vec<f32> {
        let a = (6.0 / fan_in as f32).sqrt();
        (0..n).map(|_| self.uniform(a)).collect()
    }
}

/// Table I of the paper, 96x72 (w x h must be multiples of 8), fixed pseudo-random weights.
pub fn table1(w: i64, h: i64, seed: u64) -> Vec<u8> {
    let mut r = Lcg(seed);
    let inits = vec![
        initializer("w1", &[32, 1, 5, 5], &r.weights(800, 25)),
        initializer("b1", &[32], &r.weights(32, 25)),
        initializer("w2", &[64, 32, 5, 5], &r.weights(51200, 800)),
        initializer("b2", &[64], &r.weights(64, 800)),
        initializer("w3", &[64, 32, 3, 3], &r.weights(18432, 576)),
        initializer("b3", &[32], &r.weights(32, 576)),
        initializer("w4", &[64, 1, 5, 5], &r.weights(1600, 1600)),
        initializer("b4", &[1], &[0.3]),
    ];
    let nodes = vec![
        node(
            "Conv",
            &["frame", "w1", "b1"],
            &["c1"],
            &[Attr::Ints("kernel_shape", vec![5, 5]), Attr::Ints("pads", vec![2, 2, 2, 2])],
        ),
        node("Relu", &["c1"], &["r1"], &[]),
        node("MaxPool", &["r1"], &["p1"], &[Attr::Ints("kernel_shape", vec![4, 4]), Attr::Ints("strides", vec![4, 4])]),
        node(
            "Conv",
            &["p1", "w2", "b2"],
            &["c2"],
            &[Attr::Ints("kernel_shape", vec![5, 5]), Attr::Ints("pads", vec![2, 2, 2, 2])],
        ),
        node("Relu", &["c2"], &["r2"], &[]),
        node("MaxPool", &["r2"], &["p2"], &[Attr::Ints("kernel_shape", vec![2, 2]), Attr::Ints("strides", vec![2, 2])]),
        node(
            "ConvTranspose",
            &["p2", "w3", "b3"],
            &["t3"],
            &[
                Attr::Ints("kernel_shape", vec![3, 3]),
                Attr::Ints("strides", vec![2, 2]),
                Attr::Ints("pads", vec![1, 1, 1, 1]),
                Attr::Ints("output_padding", vec![1, 1]),
            ],
        ),
        node("Relu", &["t3"], &["r3"], &[]),
        node("Concat", &["r3", "p1"], &["cat"], &[Attr::Int("axis", 1)]),
        node(
            "ConvTranspose",
            &["cat", "w4", "b4"],
            &["t4"],
            &[
                Attr::Ints("kernel_shape", vec![5, 5]),
                Attr::Ints("strides", vec![4, 4]),
                Attr::Ints("pads", vec![1, 1, 1, 1]),
                Attr::Ints("output_padding", vec![1, 1]),
            ],
        ),
        node("Relu", &["t4"], &["heatmap"], &[]),
    ];
    let dims = [Dim::N(1), Dim::N(1), Dim::N(h), Dim::N(w)];
    model(nodes, inits, value_info("frame", &dims), value_info("heatmap", &dims))
}
