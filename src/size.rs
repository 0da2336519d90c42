//! Image and feature-map sizes, always named, never a `(h, w)` or `(w, h)` tuple.
#![deny(missing_docs)]

use std::fmt;
use std::str::FromStr;

use crate::error::Error;

/// A width and a height in pixels (or feature-map cells).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct Size {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl Size {
    /// `width x height`.
    pub const fn new(width: usize, height: usize) -> Self {
        Self { width, height }
    }

    /// `width * height`.
    pub const fn pixels(self) -> usize {
        self.width * self.height
    }
}

impl fmt::Display for Size {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// `WxH`, as on the command line (`2048x512`).
impl FromStr for Size {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self, Error> {
        let bad = || Error::UnknownName {
            what: "size",
            value: s.to_string(),
            expected: "WxH (for example 2048x512)",
        };
        let lower = s.to_ascii_lowercase();
        let (w, h) = lower.split_once('x').ok_or_else(bad)?;
        match (w.trim().parse(), h.trim().parse()) {
            (Ok(width), Ok(height)) => Ok(Self { width, height }),
            _ => Err(bad()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_width_first() {
        let s: Size = "2048x512".parse().unwrap();
        assert_eq!(s, Size::new(2048, 512));
        assert_eq!(s.to_string(), "2048x512");
        assert_eq!(" 16 X 4".parse::<Size>().unwrap(), Size::new(16, 4));
        assert!("2048".parse::<Size>().is_err());
        assert!("ax2".parse::<Size>().is_err());
    }
}
