// Appended to every kernel with epilogue flags (bits of its uniform's `flags`, declared as
// `FLAG_*` host constants): `flag(FLAG_X)` reads them. Where the tuning compiles them in
// (`Tuning::compiled_flags`, llvmpipe, whose masked code runs both sides of every `if`, so a
// branch a flag switches off still costs) FLAGS holds them and the compiler drops the branches
// they switch off; elsewhere they come from the uniform, one pipeline for all of them.

const FLAGS_COMPILED: u32 = 0u; // spec
const FLAGS: u32 = 0u; // spec

fn flag(f: u32) -> bool {
    if (FLAGS_COMPILED == 1u) {
        return (FLAGS & f) != 0u;
    }
    return (p.flags & f) != 0u;
}
