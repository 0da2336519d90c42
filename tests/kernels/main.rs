//! Every kernel against a straightforward CPU reference, on random shapes including sizes that
//! are not multiples of any tile and degenerate ones.

#[path = "../common/mod.rs"]
mod common;

mod attention;
mod attention_backward;
mod batch_norm;
mod broadcast;
mod conv2d;
mod conv2d_backward;
mod finite_differences;
mod gather;
mod layernorm;
mod linear_backward;
mod loss;
mod matmul;
mod matmul_split;
mod matmul_staged;
mod optim;
mod photometric;
mod pool;
mod preprocess;
mod scoring;
mod space_to_depth;
mod squeeze_excite;
mod tokens;
mod topk;
mod winograd;
