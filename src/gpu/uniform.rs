//! The Rust twins of the shaders' `Params` uniforms. Each is declared through `uniform!`,
//! which also records its layout word by word, so the naga test can hold it against the WGSL
//! struct member by member (names, scalar types, offsets), not only by size.

/// The scalar type of one 4-byte word of a uniform.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Scalar {
    /// `u32`.
    U32,
    /// `i32`.
    I32,
    /// `f32`.
    F32,
}

/// One 4-byte word of a uniform: where it lies, what it holds, and the field it belongs to
/// (`seg.width` for a member of an array of structs; every element of an array is named alike).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Word {
    /// Byte offset in the struct.
    pub offset: usize,
    /// Its scalar type.
    pub scalar: Scalar,
    /// The field's name.
    pub field: String,
}

/// A type a uniform field may have: a 4-byte scalar, an array of them, or a nested uniform.
pub trait Member {
    /// Appends the words of a value of this type at `offset`, named `field`.
    fn words(offset: usize, field: &str, out: &mut Vec<Word>);
}

macro_rules! scalar_member {
    ($ty:ty, $scalar:ident) => {
        impl Member for $ty {
            fn words(offset: usize, field: &str, out: &mut Vec<Word>) {
                out.push(Word {
                    offset,
                    scalar: Scalar::$scalar,
                    field: field.to_string(),
                });
            }
        }
    };
}
scalar_member!(u32, U32);
scalar_member!(i32, I32);
scalar_member!(f32, F32);

impl<T: Member, const N: usize> Member for [T; N] {
    fn words(offset: usize, field: &str, out: &mut Vec<Word>) {
        for i in 0..N {
            T::words(offset + i * std::mem::size_of::<T>(), field, out);
        }
    }
}

/// The layout of a kernel's uniform, as its [`Kernel`](crate::gpu::shader::Kernel) carries it.
#[derive(Copy, Clone, Debug)]
pub struct UniformLayout {
    /// Size in bytes (0: the kernel has no uniform).
    pub size: usize,
    words: fn(usize, &str, &mut Vec<Word>),
}

impl UniformLayout {
    /// A kernel without a uniform.
    pub const NONE: UniformLayout = UniformLayout {
        size: 0,
        words: |_, _, _| {},
    };

    /// The layout of the uniform `T`.
    pub const fn of<T: Member>() -> UniformLayout {
        UniformLayout {
            size: std::mem::size_of::<T>(),
            words: T::words,
        }
    }

    /// The struct's words in order.
    pub fn words(&self) -> Vec<Word> {
        let mut out = Vec::new();
        (self.words)(0, "", &mut out);
        out
    }
}

// A kernel's identity (the pipeline cache's key) includes its uniform's size; the words follow
// from the Rust type, which the rest of the kernel's identity already fixes.
impl PartialEq for UniformLayout {
    fn eq(&self, other: &Self) -> bool {
        self.size == other.size
    }
}

impl Eq for UniformLayout {}

impl std::hash::Hash for UniformLayout {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        self.size.hash(state);
    }
}

/// Declares a uniform's Rust twin: a `#[repr(C)]` `Pod` struct whose fields are `u32`, `i32`,
/// `f32`, arrays of them or other such structs, with its [`Member`] layout.
macro_rules! uniform {
    ($(#[$meta:meta])* $vis:vis struct $name:ident {
        $($(#[$field_meta:meta])* $field_vis:vis $field:ident: $ty:ty),* $(,)?
    }) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Copy, Clone, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name {
            $($(#[$field_meta])* $field_vis $field: $ty),*
        }

        impl $crate::gpu::uniform::Member for $name {
            fn words(offset: usize, field: &str, out: &mut Vec<$crate::gpu::uniform::Word>) {
                $(
                    let name = if field.is_empty() {
                        stringify!($field).to_string()
                    } else {
                        format!("{field}.{}", stringify!($field))
                    };
                    <$ty as $crate::gpu::uniform::Member>::words(
                        offset + std::mem::offset_of!($name, $field),
                        &name,
                        out,
                    );
                )*
            }
        }
    };
}
pub(crate) use uniform;

#[cfg(test)]
mod tests {
    use super::*;

    uniform! {
        struct Inner {
            a: u32,
            b: f32,
        }
    }
    uniform! {
        struct Outer {
            n: u32,
            _pad: [u32; 3],
            inner: [Inner; 2],
            k: i32,
        }
    }

    #[test]
    fn words_follow_the_fields() {
        let layout = UniformLayout::of::<Outer>();
        assert_eq!(layout.size, 36);
        let words: Vec<(usize, Scalar, String)> = layout
            .words()
            .into_iter()
            .map(|w| (w.offset, w.scalar, w.field))
            .collect();
        let want: Vec<(usize, Scalar, String)> = [
            (0, Scalar::U32, "n"),
            (4, Scalar::U32, "_pad"),
            (8, Scalar::U32, "_pad"),
            (12, Scalar::U32, "_pad"),
            (16, Scalar::U32, "inner.a"),
            (20, Scalar::F32, "inner.b"),
            (24, Scalar::U32, "inner.a"),
            (28, Scalar::F32, "inner.b"),
            (32, Scalar::I32, "k"),
        ]
        .into_iter()
        .map(|(o, s, f)| (o, s, f.to_string()))
        .collect();
        assert_eq!(words, want);
        assert!(UniformLayout::NONE.words().is_empty());
    }
}
