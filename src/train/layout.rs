//! Where every trained tensor lives in the flat buffers of a training run.

use std::collections::HashMap;

use crate::error::{Error, Result};

/// Floats every tensor's offset is a multiple of: 256 bytes, the binding-offset alignment every
/// adapter accepts, which also keeps the vec4 kernels aligned.
pub const ALIGN: usize = 64;

/// What the optimiser does with a tensor.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ParamGroup {
    /// Trained at the backbone's learning rate (the official `_backbone.image_encoder` group).
    Backbone,
    /// Trained at the base learning rate.
    Head,
    /// Not trained (the trajectory vocabulary), but averaged into the teacher like the rest.
    Frozen,
    /// Not a parameter: BatchNorm's running statistics, which training-mode forwards move and
    /// the EMA copies into a ResNet teacher instead of averaging.
    Buffer,
}

impl ParamGroup {
    /// Whether the optimiser trains the group's tensors (they have gradients).
    pub fn is_trained(self) -> bool {
        matches!(self, ParamGroup::Backbone | ParamGroup::Head)
    }
}

/// One tensor's place: which page, where in it, how many floats.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamEntry {
    /// The official state_dict name.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// What the optimiser does with it.
    pub group: ParamGroup,
    /// The page holding it.
    pub page: usize,
    /// Its first float in the page (a multiple of [`ALIGN`]).
    pub offset: usize,
    /// Its floats (the product of the shape).
    pub len: usize,
}

/// One page of the layout: a buffer of `len` floats per role (parameters, gradients, moments,
/// teacher), its tensors ordered backbone, head, frozen, buffers.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Page {
    /// Floats in the page's buffers (a multiple of [`ALIGN`]).
    pub len: usize,
    /// Where the backbone's tensors end.
    pub backbone_end: usize,
    /// Where the trained tensors end; the frozen ones follow.
    pub trained_end: usize,
    /// Where the tensors the EMA averages end; the buffers follow.
    pub averaged_end: usize,
}

/// The layout of a run's flat buffers. Tensors are ordered by group (backbone, head, frozen,
/// buffers), then as given, and packed into pages of at most `page_limit` floats (a storage
/// binding's worth: 128 MiB on lavapipe is less than a full model) without splitting a tensor,
/// each at an offset aligned to [`ALIGN`]. The tensors of one module (one name up to its last
/// dot, consecutive, one group: a BatchNorm's weight and bias) share a page when they fit one,
/// so a kernel reaches them all through one binding.
#[derive(Clone, Debug)]
pub struct ParamLayout {
    entries: Vec<ParamEntry>,
    pages: Vec<Page>,
    by_name: HashMap<String, usize>,
}

impl ParamLayout {
    /// Lays out `tensors` (name, shape, group). Refuses an empty list, a name given twice, an
    /// empty tensor and one larger than a page.
    pub fn new(tensors: &[(String, Vec<usize>, ParamGroup)], page_limit: usize) -> Result<Self> {
        let what = "parameter layout";
        let page_limit = page_limit - page_limit % ALIGN;
        if tensors.is_empty() {
            return Err(Error::shape(what, "no tensors"));
        }
        if page_limit == 0 {
            return Err(Error::shape(
                what,
                format!("a page must hold at least {ALIGN} floats"),
            ));
        }
        let mut order: Vec<usize> = (0..tensors.len()).collect();
        order.sort_by_key(|&i| tensors[i].2);
        let mut entries = Vec::with_capacity(tensors.len());
        let mut by_name = HashMap::with_capacity(tensors.len());
        let mut pages: Vec<Page> = Vec::new();
        let lens = tensors
            .iter()
            .map(|(name, shape, _)| {
                let len = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
                match len {
                    Some(0) | None => Err(Error::shape(
                        what,
                        format!("tensor {name} has shape {shape:?}, with no floats or too many"),
                    )),
                    Some(n) => Ok(n),
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let padded = |i: usize| lens[i].div_ceil(ALIGN) * ALIGN;
        let module = |i: usize| {
            let (name, _, group) = &tensors[i];
            (name.rsplit_once('.').map_or("", |(m, _)| m), *group)
        };
        let mut used = page_limit; // no page open yet
        for (at, &i) in order.iter().enumerate() {
            let (name, shape, group) = &tensors[i];
            let len = lens[i];
            let padded_len = padded(i);
            if padded_len > page_limit {
                return Err(Error::shape(
                    what,
                    format!("tensor {name} ({len} floats) is larger than a page ({page_limit})"),
                ));
            }
            // At a module's first tensor, the room the whole module needs, if one page holds it.
            let starts_module = at == 0 || module(order[at - 1]) != module(i);
            let module_len: usize = order[at..]
                .iter()
                .take_while(|&&j| module(j) == module(i))
                .map(|&j| padded(j))
                .sum();
            let needed = if starts_module && module_len <= page_limit {
                module_len
            } else {
                padded_len
            };
            if used + needed > page_limit {
                pages.push(Page {
                    len: 0,
                    backbone_end: 0,
                    trained_end: 0,
                    averaged_end: 0,
                });
                used = 0;
            }
            let padded = padded_len;
            let page = pages.len() - 1;
            let span = &mut pages[page];
            span.len = used + padded;
            if *group == ParamGroup::Backbone {
                span.backbone_end = span.len;
            }
            if group.is_trained() {
                span.trained_end = span.len;
            }
            if *group != ParamGroup::Buffer {
                span.averaged_end = span.len;
            }
            if by_name.insert(name.clone(), entries.len()).is_some() {
                return Err(Error::shape(what, format!("tensor {name} is named twice")));
            }
            entries.push(ParamEntry {
                name: name.clone(),
                shape: shape.clone(),
                group: *group,
                page,
                offset: used,
                len,
            });
            used += padded;
        }
        // A page's head tensors start where its backbone ends: a page without backbone tensors
        // still has backbone_end 0, and one without trained tensors trained_end 0.
        for page in &mut pages {
            page.trained_end = page.trained_end.max(page.backbone_end);
            page.averaged_end = page.averaged_end.max(page.trained_end);
        }
        Ok(Self {
            entries,
            pages,
            by_name,
        })
    }

    /// Every tensor, in layout order.
    pub fn entries(&self) -> &[ParamEntry] {
        &self.entries
    }

    /// The pages, in order.
    pub fn pages(&self) -> &[Page] {
        &self.pages
    }

    /// The tensor named `name`, if the layout has it.
    pub fn get(&self, name: &str) -> Option<&ParamEntry> {
        self.by_name.get(name).map(|&i| &self.entries[i])
    }

    /// Floats of trained tensors (the parameter count the optimiser sees, without padding).
    pub fn trained_floats(&self) -> usize {
        self.entries
            .iter()
            .filter(|e| e.group.is_trained())
            .map(|e| e.len)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(name: &str, shape: &[usize], group: ParamGroup) -> (String, Vec<usize>, ParamGroup) {
        (name.to_owned(), shape.to_vec(), group)
    }

    #[test]
    fn tensors_are_grouped_aligned_and_paged() {
        use ParamGroup::*;
        let layout = ParamLayout::new(
            &[
                t("head.a", &[3, 5], Head),
                t("vocab", &[100], Frozen),
                t("backbone.conv", &[64, 3], Backbone),
                t("head.b", &[1], Head),
                t("backbone.bn", &[70], Backbone),
            ],
            256,
        )
        .unwrap();
        let names: Vec<_> = layout.entries().iter().map(|e| e.name.as_str()).collect();
        assert_eq!(
            names,
            ["backbone.conv", "backbone.bn", "head.a", "head.b", "vocab"]
        );
        let place = |n: &str| {
            let e = layout.get(n).unwrap();
            (e.page, e.offset, e.len)
        };
        // 192 + 128 does not fit 256: the second backbone tensor opens page 1.
        assert_eq!(place("backbone.conv"), (0, 0, 192));
        assert_eq!(place("backbone.bn"), (1, 0, 70));
        assert_eq!(place("head.a"), (1, 128, 15));
        assert_eq!(place("head.b"), (1, 192, 1));
        assert_eq!(place("vocab"), (2, 0, 100));
        let page = |i: usize| layout.pages()[i];
        assert_eq!(
            page(0),
            Page {
                len: 192,
                backbone_end: 192,
                trained_end: 192,
                averaged_end: 192,
            }
        );
        assert_eq!(
            page(1),
            Page {
                len: 256,
                backbone_end: 128,
                trained_end: 256,
                averaged_end: 256,
            }
        );
        assert_eq!(
            page(2),
            Page {
                len: 128,
                backbone_end: 0,
                trained_end: 0,
                averaged_end: 128,
            }
        );
        assert_eq!(layout.trained_floats(), 192 + 70 + 15 + 1);
        assert!(layout.get("nothing").is_none());
    }

    #[test]
    fn bad_layouts_are_refused_by_name() {
        use ParamGroup::*;
        let err = |tensors: &[(String, Vec<usize>, ParamGroup)], limit| {
            ParamLayout::new(tensors, limit).unwrap_err().to_string()
        };
        assert!(err(&[], 256).contains("no tensors"));
        assert!(err(&[t("a", &[4], Head), t("a", &[4], Head)], 256).contains("a is named twice"));
        assert!(err(&[t("empty", &[0, 3], Head)], 256).contains("empty"));
        assert!(err(&[t("big", &[300], Head)], 256).contains("big (300 floats) is larger"));
        assert!(err(&[t("a", &[4], Head)], 10).contains("at least 64"));
        assert!(err(&[t("huge", &[usize::MAX, 2], Head)], 256).contains("huge"));
    }

    #[test]
    fn a_modules_tensors_share_a_page_and_buffers_come_last() {
        use ParamGroup::*;
        let layout = ParamLayout::new(
            &[
                t("conv.weight", &[100], Backbone),
                t("bn.weight", &[64], Backbone),
                t("bn.bias", &[64], Backbone),
                t("bn.running_mean", &[64], Buffer),
                t("bn.running_var", &[64], Buffer),
                t("vocab", &[64], Frozen),
            ],
            192,
        )
        .unwrap();
        let place = |n: &str| {
            let e = layout.get(n).unwrap();
            (e.page, e.offset)
        };
        // bn.weight alone would fit after conv.weight (128 + 64 floats), but not with its bias.
        assert_eq!(place("conv.weight"), (0, 0));
        assert_eq!(place("bn.weight"), (1, 0));
        assert_eq!(place("bn.bias"), (1, 64));
        assert_eq!(place("vocab"), (1, 128));
        assert_eq!(place("bn.running_mean"), (2, 0));
        assert_eq!(place("bn.running_var"), (2, 64));
        assert_eq!(layout.pages()[1].averaged_end, 192);
        assert_eq!(
            layout.pages()[2],
            Page {
                len: 128,
                backbone_end: 0,
                trained_end: 0,
                averaged_end: 0,
            }
        );
        assert_eq!(layout.trained_floats(), 100 + 128);
    }
}
