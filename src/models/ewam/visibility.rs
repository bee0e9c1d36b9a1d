//! EWAM's attention sources and its visibility table (SPEC sections 4 and
//! 8), the one description both the CPU reference and the GPU layout read.
//!
//! Sources, in telemetry order: `0 vl_text, 1 vl_image, 2 condition,
//! 3 future, 4 action` ([`Source`]; the kernels see them as
//! [`SourceId`]s). Key streams ([`KvSource`]): condition, future, action and
//! VL (text and image rows). Query groups ([`Query`]): VL (its own pass
//! under the asymmetric mask), condition, future and action; their rows of
//! `attention.allocation_queries` follow [`Query::TELEMETRY`]. [`Mask`] is
//! the table in force (asymmetric with an isolated or a full condition
//! frame, or bidirectional); [`visible`] is the table by source; [`table`]
//! the same table by stream for the kernels' tile lists, with the action
//! queries steered (interventions and injection act on them only).

use ewam_kernels::attention::{SourceId, Visibility};

use super::{AttentionMask, ConditionAttention, Config};

/// Which visibility table a model's joint attention uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mask {
    /// SPEC section 4, condition queries on condition keys only.
    Isolated,
    /// SPEC section 4, condition queries on condition and future keys.
    Full,
    /// SPEC section 8: every query row reads every key.
    Bidirectional,
}

impl Mask {
    pub fn of(cfg: &Config) -> Mask {
        match (cfg.attention_mask, cfg.video.condition_attention) {
            (AttentionMask::Bidirectional, _) => Mask::Bidirectional,
            (_, ConditionAttention::Full) => Mask::Full,
            (_, ConditionAttention::Isolated) => Mask::Isolated,
        }
    }
}

/// The key sources of the telemetry, in SPEC order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Source {
    VlText = 0,
    VlImage = 1,
    Condition = 2,
    Future = 3,
    Action = 4,
}

/// `SourceId::new(i)` in a constant: a source past the kernels' telemetry
/// slots stops the build.
const fn id(i: usize) -> SourceId {
    match SourceId::new(i) {
        Some(id) => id,
        None => panic!("EWAM's sources must fit the attention kernels' MAX_SOURCES"),
    }
}

/// The kernel id of every source, by [`Source::index`].
const IDS: [SourceId; 5] = [id(0), id(1), id(2), id(3), id(4)];

impl Source {
    pub const ALL: [Source; 5] = [
        Source::VlText,
        Source::VlImage,
        Source::Condition,
        Source::Future,
        Source::Action,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Source::VlText => "vl_text",
            Source::VlImage => "vl_image",
            Source::Condition => "condition",
            Source::Future => "future",
            Source::Action => "action",
        }
    }

    /// Position in telemetry order.
    pub fn index(self) -> usize {
        self as usize
    }

    /// What the attention kernels call it.
    pub fn id(self) -> SourceId {
        IDS[self.index()]
    }

    /// Its bit in the kernels' hide and injection masks.
    pub fn bit(self) -> u32 {
        self.id().bit()
    }
}

/// A key stream of the joint attention, whose post-rope K/V can be captured
/// and injected (SPEC section 8), in the order its key tiles are listed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KvSource {
    Condition,
    Future,
    Action,
    /// The VL stream (text and image tokens).
    Vl,
}

impl KvSource {
    pub const ALL: [KvSource; 4] = [
        KvSource::Condition,
        KvSource::Future,
        KvSource::Action,
        KvSource::Vl,
    ];

    pub fn parse(s: &str) -> Option<KvSource> {
        KvSource::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Its name, also the name of its stream in the tile lists.
    pub fn name(self) -> &'static str {
        match self {
            KvSource::Condition => "condition",
            KvSource::Future => "future",
            KvSource::Action => "action",
            KvSource::Vl => "vl",
        }
    }

    /// The telemetry sources whose keys come from this stream.
    pub fn sources(self) -> &'static [Source] {
        match self {
            KvSource::Condition => &[Source::Condition],
            KvSource::Future => &[Source::Future],
            KvSource::Action => &[Source::Action],
            KvSource::Vl => &[Source::VlText, Source::VlImage],
        }
    }
}

/// Query groups of the attention.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Query {
    /// VL queries: their own pass before the steps (asymmetric), or rows of
    /// every step's joint attention (bidirectional).
    Vl,
    Condition,
    Future,
    Action,
}

impl Query {
    pub const ALL: [Query; 4] = [Query::Vl, Query::Condition, Query::Future, Query::Action];
    /// The query streams in the order of `attention.allocation_queries`
    /// (SPEC section 8): condition, future, action, VL.
    pub const TELEMETRY: [Query; 4] = [Query::Condition, Query::Future, Query::Action, Query::Vl];

    /// Its row in `attention.allocation_queries`.
    pub fn telemetry_row(self) -> usize {
        match self {
            Query::Condition => 0,
            Query::Future => 1,
            Query::Action => 2,
            Query::Vl => 3,
        }
    }

    /// The name of its stream in the tile lists.
    pub fn name(self) -> &'static str {
        match self {
            Query::Vl => "vl",
            Query::Condition => "condition",
            Query::Future => "future",
            Query::Action => "action",
        }
    }
}

/// The `[B, steps, layers, 5]` rows of stream `query` out of an
/// `attention.allocation_queries [B, steps, layers, 4, 5]` (the action row
/// is `attention.allocation`).
pub fn rows_of(queries: &[f32], query: Query) -> Vec<f32> {
    let o = query.telemetry_row() * 5;
    queries
        .chunks_exact(Query::TELEMETRY.len() * 5)
        .flat_map(|c| c[o..o + 5].to_vec())
        .collect()
}

/// The SPEC visibility table (sections 4 and 8): may a `query` row read a
/// key of `source`? (Asymmetric: VL queries only ever read VL keys.
/// Bidirectional: everything. Padded VL tokens are never keys.)
pub fn visible(query: Query, source: Source, mask: Mask) -> bool {
    use Source::*;
    if mask == Mask::Bidirectional {
        return true;
    }
    match (query, source) {
        (Query::Vl, VlText | VlImage) => true,
        (Query::Vl, _) => false,
        (Query::Condition, Condition) => true,
        (Query::Condition, Future) => mask == Mask::Full,
        (Query::Condition, _) => false,
        (Query::Future, Condition | Future) => true,
        (Query::Future, _) => false,
        (Query::Action, _) => true,
    }
}

/// [`visible`] by stream, for the kernels: every query group reads the key
/// streams whose sources it sees, in [`KvSource::ALL`] order; the action
/// queries are steered.
pub fn table(mask: Mask) -> Visibility {
    Query::ALL
        .into_iter()
        .fold(Visibility::default(), |vis, q| {
            let keys: Vec<&str> = KvSource::ALL
                .into_iter()
                .filter(|k| k.sources().iter().all(|&s| visible(q, s, mask)))
                .map(KvSource::name)
                .collect();
            match q {
                Query::Action => vis.steered(q.name(), &keys),
                _ => vis.with(q.name(), &keys),
            }
        })
}

/// The VL stream's key sources row by row (per sample: image tokens
/// `vl_image`, the others `vl_text`) from its image masks.
pub fn vl_row_sources(image_mask: &[Vec<bool>]) -> Vec<Vec<SourceId>> {
    image_mask
        .iter()
        .map(|m| {
            m.iter()
                .map(|&img| if img { Source::VlImage } else { Source::VlText }.id())
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use Mask::*;

    #[test]
    fn visibility_table() {
        assert!(!visible(Query::Condition, Source::Future, Isolated));
        assert!(visible(Query::Condition, Source::Future, Full));
        assert!(!visible(Query::Future, Source::Action, Full));
        assert!(!visible(Query::Future, Source::VlText, Full));
        assert!(Source::ALL
            .iter()
            .all(|&s| visible(Query::Action, s, Isolated)));
        for q in Query::ALL {
            assert!(Source::ALL.iter().all(|&s| visible(q, s, Bidirectional)));
        }
        let row: Vec<usize> = Query::TELEMETRY.iter().map(|q| q.telemetry_row()).collect();
        assert_eq!(row, [0, 1, 2, 3]);
    }

    #[test]
    fn mask_of_a_config() {
        let mut c = Config::tiny();
        assert_eq!(Mask::of(&c), Isolated);
        c.video.condition_attention = ConditionAttention::Full;
        assert_eq!(Mask::of(&c), Full);
        c.attention_mask = AttentionMask::Bidirectional;
        assert_eq!(Mask::of(&c), Bidirectional);
    }

    /// The table by stream is SPEC's (the order of the key streams is the
    /// order of the key tiles, which the outputs depend on).
    #[test]
    fn table_by_stream() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        for (mode, cond) in [
            (Isolated, s(&["condition"])),
            (Full, s(&["condition", "future"])),
        ] {
            let t = table(mode);
            let want = [
                ("action", s(&["condition", "future", "action", "vl"])),
                ("future", s(&["condition", "future"])),
                ("condition", cond.clone()),
                ("vl", s(&["vl"])),
            ];
            for (q, keys) in want {
                assert_eq!(t.keys(q), Some(&keys[..]), "{mode:?} {q}");
                assert_eq!(t.is_steered(q), q == "action");
            }
        }
        let t = table(Bidirectional);
        let all = s(&["condition", "future", "action", "vl"]);
        for q in ["action", "future", "condition", "vl"] {
            assert_eq!(t.keys(q), Some(&all[..]), "bidirectional {q}");
            assert_eq!(t.is_steered(q), q == "action");
        }
    }

    /// A stream's sources are seen together or not at all, so the table by
    /// stream loses nothing.
    #[test]
    fn streams_are_seen_whole() {
        for mode in [Isolated, Full, Bidirectional] {
            for q in Query::ALL {
                for k in KvSource::ALL {
                    let seen = k.sources().iter().map(|&s| visible(q, s, mode));
                    let seen: Vec<bool> = seen.collect();
                    assert!(seen.iter().all(|&v| v == seen[0]), "{q:?} {k:?}");
                }
            }
        }
    }

    #[test]
    fn ids_follow_telemetry_order() {
        for (i, s) in Source::ALL.into_iter().enumerate() {
            assert_eq!((s.index(), s.id().index(), s.bit()), (i, i, 1 << i));
        }
        let rows = vl_row_sources(&[vec![false, true]]);
        assert_eq!(rows, vec![vec![Source::VlText.id(), Source::VlImage.id()]]);
        assert_eq!(KvSource::parse("vl"), Some(KvSource::Vl));
        assert_eq!(KvSource::parse("video"), None);
    }
}
