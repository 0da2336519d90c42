
// The output row (or column) whose window puts tap `tap` on input row (column) `i` of a
// convolution, or -1 if none does: i + pad - tap must be a whole number of strides, inside the
// output's `out_len`. Shared by the input gradients' gathers.
fn reaching_output(i: u32, pad: u32, tap: u32, stride: u32, out_len: u32) -> i32 {
    let t = i32(i + pad) - i32(tap);
    let o = t / i32(stride);
    if ((t < 0) | (t % i32(stride) != 0) | (o >= i32(out_len))) {
        return -1;
    }
    return o;
}
