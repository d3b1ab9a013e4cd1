//! The hash table's bins, packed: each bin's sorted basis ids stored as Rice-coded gaps.
//!
//! A bin of a large map holds hundreds to thousands of basis ids out of tens of millions, sorted
//! (so that a map region is a few id runs per bin). Their gaps are what carries information: on
//! the 1,000-tile map their mean is about 16,000, so 32-bit ids spend half their bits on
//! nothing. Here every bin has a Rice parameter `k` (the best for its gaps, found near
//! `log2(mean · ln 2)`), and its ids come in blocks of [`BLOCK`]: a block's first id is stored
//! whole beside the byte where its code starts, and the other ids as gaps — first the `k` low
//! bits of every gap, then every gap's `gap >> k` as that many zero bits and a one, least
//! significant bit first. Two streams, so that decoding reads the low bits at fixed places,
//! apart from the chain through the unary parts, whose ends it finds by clearing the lowest set
//! bit of 56 bits at a time (about 0.6 of the time of counting zeros one gap at a time,
//! `docs/BENCHMARKS.md`, "A faster Rice decoder"). Each bin's head (block index, count, `k`, and
//! its first block's head) sits in one 16-byte record, so a vote reads one record and the code
//! for a bin of up to [`BLOCK`] ids. About 1.9 bytes an entry instead of 4 (`docs/BENCHMARKS.md`);
//! a region's run is found by a binary search over the block heads and decoded from there.
//!
//! The code itself is bytes kept apart from this table, so that a map file can hand them over
//! in place. Decoding never reads out of bounds and never loops without consuming bits: a
//! damaged code gives wrong ids (which the vote's callers look up with `Option`s), not a
//! panic. The table's own structure is checked in O(bins + blocks) when a map loads.

use serde::{Deserialize, Serialize};

use crate::HashError;

/// Ids per block: each block's head costs 8 bytes.
pub const BLOCK: usize = 128;

/// Entries a bin may hold: its count shares a word with its Rice parameter.
const MAX_BIN_ENTRIES: u32 = 1 << 27;

/// One bin's head: what a vote reads first, in one place (a cache line holds four).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
struct BinHead {
    /// Index of its first block in [`PackedBins::blocks`].
    first_block: u32,
    /// Entries `<< 5 |` the Rice parameter (0–31).
    count_k: u32,
    /// Its first block's head, repeated here: a bin of one block needs no other look-up.
    first: BlockHead,
}

/// One block's head.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
struct BlockHead {
    /// The block's first id.
    id: u32,
    /// The byte of the code where its gaps start.
    offset: u32,
}

/// The bins' table: a head per bin, a head per block.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct PackedBins {
    #[serde(with = "crate::raw")]
    bins: Vec<BinHead>,
    #[serde(with = "crate::raw")]
    blocks: Vec<BlockHead>,
}

/// Writes bits least significant first.
struct BitWriter {
    bytes: Vec<u8>,
    acc: u64,
    n: u32,
}

impl BitWriter {
    fn put(&mut self, value: u64, bits: u32) {
        debug_assert!(bits <= 32);
        self.acc |= (value & ((1u64 << bits) - 1)) << self.n;
        self.n += bits;
        while self.n >= 8 {
            self.bytes.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    fn zeros(&mut self, mut count: u64) {
        while count > 0 {
            let c = count.min(32) as u32;
            self.put(0, c);
            count -= c as u64;
        }
    }

    /// Pads to a byte boundary.
    fn align(&mut self) {
        if self.n > 0 {
            self.put(0, 8 - self.n);
        }
    }
}

/// At least 57 bits of `codes` from bit `pos` on, low bits first; zeros past the end.
#[inline(always)]
fn window(codes: &[u8], pos: u64) -> u64 {
    let i = (pos >> 3) as usize;
    let word = match codes.get(i..i + 8) {
        Some(w) => u64::from_le_bytes(w.try_into().unwrap_or([0; 8])),
        None => {
            let mut w = [0u8; 8];
            let tail = codes.get(i..).unwrap_or_default();
            let n = tail.len().min(8);
            w[..n].copy_from_slice(&tail[..n]);
            u64::from_le_bytes(w)
        }
    };
    word >> (pos & 7)
}

/// Appends the `count` ids of a block — `first`, then the Rice-coded gaps (parameter `k`)
/// from byte `offset` of `codes` on: the `count − 1` low parts of `k` bits, then the unary
/// parts — to `out`, those below `until`: the ids are ascending, so decoding stops at the first
/// that is not. A damaged code stops early too: at the end of the code, or where an id would pass
/// `u32::MAX`.
fn decode_block(codes: &[u8], offset: u32, first: u32, count: usize, k: u32, until: u64, out: &mut Vec<u32>) {
    let until = until.min(u32::MAX as u64 + 1);
    if count == 0 || first as u64 >= until {
        return;
    }
    let gaps = (count - 1).min(BLOCK - 1);
    let (end, mask) = (codes.len() as u64 * 8, (1u64 << k) - 1);
    // The block's ids, gathered in an array of their own and appended to `out` in one copy.
    let mut ids = [0u32; BLOCK];
    ids[0] = first;
    let mut n = 1;
    // The unary stream in chunks of `CHUNK` bits from bit `upos` on, each of its ones ending a
    // gap's unary part: the ones are found by clearing the lowest in turn, so the chain from one
    // id to the next is a bit cleared and a sum, not a shift by a count just found. The low bits
    // are read at their fixed places, from bit `lpos` on.
    const CHUNK: u64 = 56;
    let mut lpos = offset as u64 * 8;
    let mut upos = lpos + gaps as u64 * k as u64;
    let (mut id, mut q) = (first as u64, 0u64);
    'stream: while upos < end && n <= gaps {
        let mut ones = window(codes, upos) & ((1u64 << CHUNK) - 1);
        // The bit after the last one found in this chunk.
        let mut from = 0u64;
        while ones != 0 && n <= gaps {
            let at = ones.trailing_zeros() as u64;
            ones &= ones - 1;
            // (A damaged code's unary part may be long; capped, it still ends the block.)
            id += ((q + at - from).min(u32::MAX as u64) << k) | (window(codes, lpos) & mask);
            if id >= until {
                break 'stream;
            }
            ids[n] = id as u32;
            n += 1;
            lpos += k as u64;
            (q, from) = (0, at + 1);
        }
        q += CHUNK - from;
        upos += CHUNK;
    }
    out.extend_from_slice(&ids[..n]);
}

/// The Rice parameter that codes `gaps` (their sum and count) in the fewest bits, near
/// `log2(mean · ln 2)`.
fn best_k(gaps: &[u32]) -> u32 {
    if gaps.is_empty() {
        return 0;
    }
    let mean = gaps.iter().map(|&g| g as f64).sum::<f64>() / gaps.len() as f64;
    let guess = (mean * std::f64::consts::LN_2).max(1.0).log2().floor() as u32;
    let cost = |k: u32| gaps.iter().map(|&g| (g >> k) as u64).sum::<u64>() + (k as u64 + 1) * gaps.len() as u64;
    (guess.saturating_sub(1)..=(guess + 1).min(31)).min_by_key(|&k| cost(k)).unwrap_or(guess.min(31))
}

/// Where the ids of `range` lie in `run` (ascending): a binary search for the first, then a
/// walk to the end of the span, which its callers copy or filter anyway. (A vote's span in a
/// bin is a few ids of its class, where a second search took five or so unpredictable steps.)
fn span_of(run: &[u32], range: std::ops::Range<u32>) -> std::ops::Range<usize> {
    let i = run.partition_point(|&id| id < range.start);
    i..i + run.get(i..).unwrap_or_default().iter().take_while(|&&id| id < range.end).count()
}

/// Keeps of `out[start..]` (ascending) the ids that lie in one of `ranges` (ascending, disjoint).
fn keep_in(out: &mut Vec<u32>, start: usize, ranges: &[std::ops::Range<u32>]) {
    if let [range] = ranges {
        // A vote's case: the ids kept are one run, found by two binary searches and moved in
        // one copy rather than tested one by one.
        let Some(tail) = out.get(start..) else { return };
        let (lo, hi) = (tail.partition_point(|&id| id < range.start), tail.partition_point(|&id| id < range.end));
        out.copy_within(start + lo..start + hi, start);
        out.truncate(start + hi - lo);
        return;
    }
    let Some(&first) = out.get(start) else { return };
    let mut k = ranges.partition_point(|r| r.end <= first);
    let mut kept = start;
    for i in start..out.len() {
        let id = out[i];
        while k < ranges.len() && ranges[k].end <= id {
            k += 1;
        }
        if k < ranges.len() && ranges[k].start <= id {
            out[kept] = id;
            kept += 1;
        }
    }
    out.truncate(kept);
}

impl BinHead {
    fn count(&self) -> usize {
        (self.count_k >> 5) as usize
    }

    fn k(&self) -> u32 {
        self.count_k & 31
    }
}

impl PackedBins {
    /// Packs `entries`, bin after bin (`entry_start` has `bins + 1` offsets into it; every
    /// bin's ids sorted). Returns the table and the code.
    pub(crate) fn pack(entry_start: &[u32], entries: &[u32]) -> Result<(Self, Vec<u8>), HashError> {
        let bins = entry_start.len().saturating_sub(1);
        let mut me = Self { bins: Vec::with_capacity(bins), blocks: Vec::with_capacity(entries.len() / BLOCK + bins) };
        let mut out = BitWriter { bytes: Vec::with_capacity(entries.len() * 2 + 8), acc: 0, n: 0 };
        let mut gaps: Vec<u32> = Vec::new();
        for b in 0..bins {
            let ids = entries.get(entry_start[b] as usize..entry_start[b + 1] as usize).unwrap_or_default();
            if ids.len() >= MAX_BIN_ENTRIES as usize {
                return Err(HashError::TooManyFeatures(entries.len()));
            }
            // The gaps within each block: BLOCK − 1 of them for every block but the last.
            gaps.clear();
            gaps.extend(ids.chunks(BLOCK).flat_map(|block| block.windows(2).map(|w| w[1].wrapping_sub(w[0]))));
            let k = best_k(&gaps);
            let first_block = me.blocks.len() as u32;
            for (i, block) in ids.chunks(BLOCK).enumerate() {
                if out.bytes.len() >= u32::MAX as usize {
                    return Err(HashError::TooManyFeatures(entries.len()));
                }
                me.blocks.push(BlockHead { id: block[0], offset: out.bytes.len() as u32 });
                let block_gaps = &gaps[i * (BLOCK - 1)..i * (BLOCK - 1) + block.len() - 1];
                // The low bits of every gap, then their unary parts: two streams, so that
                // decoding reads the low bits at fixed places, apart from the unary chain.
                for &gap in block_gaps {
                    out.put(gap as u64, k);
                }
                for &gap in block_gaps {
                    out.zeros((gap >> k) as u64);
                    out.put(1, 1);
                }
                out.align();
            }
            let first = me.blocks.get(first_block as usize).copied().unwrap_or_default();
            me.bins.push(BinHead { first_block, count_k: (ids.len() as u32) << 5 | k, first });
        }
        // Eight bytes of slack, so that every window of a block's code reads a whole word.
        out.bytes.extend_from_slice(&[0; 8]);
        Ok((me, out.bytes))
    }

    /// Number of bins.
    pub(crate) fn len(&self) -> usize {
        self.bins.len()
    }

    /// Number of entries.
    pub(crate) fn entry_count(&self) -> usize {
        self.bins.iter().map(BinHead::count).sum()
    }

    /// Bytes of the table (the code apart).
    pub(crate) fn table_bytes(&self) -> usize {
        self.bins.len() * std::mem::size_of::<BinHead>() + self.blocks.len() * std::mem::size_of::<BlockHead>()
    }

    /// The head of the `i`-th block of `bin`: the copy in the bin's own head for the first.
    fn block_head<'a>(&'a self, bin: &'a BinHead, i: usize) -> Option<&'a BlockHead> {
        if i == 0 {
            Some(&bin.first)
        } else {
            self.blocks.get(bin.first_block as usize + i)
        }
    }

    /// Appends the ids below `until` of the `i`-th block of `bin`.
    fn block_of(&self, codes: &[u8], bin: &BinHead, i: usize, until: u64, out: &mut Vec<u32>) {
        if let Some(h) = self.block_head(bin, i) {
            let left = bin.count().saturating_sub(i * BLOCK);
            decode_block(codes, h.offset, h.id, left.min(BLOCK), bin.k(), until, out);
        }
    }

    /// Appends the ids of blocks `blocks` of `bin` that lie in one of `ranges` (ascending,
    /// disjoint), decoding none past the last range.
    fn decode_blocks(
        &self,
        codes: &[u8],
        bin: &BinHead,
        blocks: std::ops::Range<usize>,
        ranges: &[std::ops::Range<u32>],
        out: &mut Vec<u32>,
    ) {
        let until = ranges.last().map_or(0, |r| r.end as u64);
        for i in blocks {
            let start = out.len();
            self.block_of(codes, bin, i, until, out);
            keep_in(out, start, ranges);
        }
    }

    /// Appends bin `b`'s ids to `out`.
    pub(crate) fn decode(&self, codes: &[u8], b: usize, out: &mut Vec<u32>) {
        let Some(bin) = self.bins.get(b) else { return };
        out.reserve(bin.count());
        for i in 0..bin.count().div_ceil(BLOCK) {
            self.block_of(codes, bin, i, u64::MAX, out);
        }
    }

    /// Appends bin `b`'s ids that lie in any of `ranges` (ascending, disjoint) to `out`: a binary
    /// search over the block heads per range, and each block that may hold ids of the ranges
    /// decoded once, however many ranges it serves.
    pub(crate) fn decode_ranges(&self, codes: &[u8], b: usize, ranges: &[std::ops::Range<u32>], out: &mut Vec<u32>) {
        let Some(bin) = self.bins.get(b) else { return };
        let mut next = 0;
        for r in ranges {
            // Blocks decoded for an earlier range are not decoded again.
            let (from, to) = self.blocks_for(bin, r);
            self.decode_blocks(codes, bin, from.max(next)..to, ranges, out);
            next = next.max(to);
        }
    }

    /// [`Self::decode_ranges`] of one range for each of `bins` in turn, appending to `ids` and
    /// after each bin the length of `ids` to `ends`. In passes over all the bins, so that the
    /// waits of each pass's look-ups, independent of one another, overlap: the bins' heads, then
    /// the block heads' search, then the first byte of each stream of each bin's first block,
    /// then the decoding.
    pub(crate) fn decode_range_each(
        &self,
        codes: &[u8],
        bins: &[u32],
        range: &std::ops::Range<u32>,
        ids: &mut Vec<u32>,
        ends: &mut Vec<u32>,
    ) {
        let heads: Vec<BinHead> =
            bins.iter().map(|&b| self.bins.get(b as usize).copied().unwrap_or_default()).collect();
        let spans: Vec<(usize, usize)> = heads.iter().map(|bin| self.blocks_for(bin, range)).collect();
        let warm = heads.iter().zip(&spans).filter(|(_, (from, to))| from < to).fold(0u8, |x, (bin, &(from, _))| {
            let (at, unary) = self.streams(bin, from);
            x ^ codes.get(at).copied().unwrap_or(0) ^ codes.get(unary).copied().unwrap_or(0)
        });
        std::hint::black_box(warm);
        for (bin, &(from, to)) in heads.iter().zip(&spans) {
            self.decode_blocks(codes, bin, from..to, std::slice::from_ref(range), ids);
            ends.push(ids.len() as u32);
        }
    }

    /// The blocks of `bin` (numbered from its first) that may hold ids of `r`: from the last
    /// block that starts below the range (ids may repeat across a block boundary) to the last
    /// that starts inside it. A bin of one block needs no look-up beyond its head.
    fn blocks_for(&self, bin: &BinHead, r: &std::ops::Range<u32>) -> (usize, usize) {
        let blocks = bin.count().div_ceil(BLOCK);
        if blocks <= 1 {
            return (0, (blocks == 1 && bin.first.id < r.end) as usize);
        }
        let j0 = bin.first_block as usize;
        let heads = self.blocks.get(j0..j0 + blocks).unwrap_or_default();
        (heads.partition_point(|h| h.id < r.start).saturating_sub(1), heads.partition_point(|h| h.id < r.end))
    }

    /// Where the `i`-th block of `bin` has its code: the bytes its low bits and its unary parts
    /// start at.
    fn streams(&self, bin: &BinHead, i: usize) -> (usize, usize) {
        let at = self.block_head(bin, i).map_or(0, |h| h.offset as usize);
        let count = bin.count().saturating_sub(i * BLOCK).min(BLOCK);
        (at, at + (count.saturating_sub(1) * bin.k() as usize) / 8)
    }

    /// Checks the table against a code of `code_len` bytes and `ids` possible ids: every bin's
    /// blocks where the bins before it end, block offsets in order and within the code, block
    /// heads sorted within each bin and below `ids`. `Err` says what is wrong.
    pub(crate) fn check(&self, code_len: usize, ids: usize) -> Result<(), String> {
        let mut next_block = 0usize;
        for (b, bin) in self.bins.iter().enumerate() {
            let blocks = bin.count().div_ceil(BLOCK);
            let heads = self.blocks.get(next_block..next_block + blocks);
            let Some(heads) = heads.filter(|_| bin.first_block as usize == next_block) else {
                return Err(format!("bin {b}: its blocks are not where the bins before it end"));
            };
            if heads.first().is_some_and(|h| *h != bin.first) {
                return Err(format!("bin {b}: its head disagrees with its first block"));
            }
            let sorted = heads.windows(2).fold(true, |ok, w| ok & (w[0].id <= w[1].id));
            if !sorted || heads.last().is_some_and(|h| h.id as usize >= ids) {
                return Err(format!("bin {b}: block heads out of order or naming no basis"));
            }
            next_block += blocks;
        }
        if next_block != self.blocks.len() {
            return Err("blocks that belong to no bin".into());
        }
        let in_order = self.blocks.windows(2).fold(true, |ok, w| ok & (w[0].offset <= w[1].offset));
        if !in_order || self.blocks.last().is_some_and(|h| h.offset as usize > code_len) {
            return Err("block offsets out of order or beyond the code".into());
        }
        Ok(())
    }
}

/// Maps whose entries take at most this many bytes as 32-bit words also keep them unpacked
/// ([`PlainBins`]): a vote then copies runs instead of decoding them, about a sixth faster on the
/// standard map. Larger maps (the 10,000-tile map's would take 3.4 GB) vote from the code alone.
pub const PLAIN_MAX_BYTES: usize = 1 << 30;

/// Every bin's ids as plain words, bin after bin.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct PlainBins {
    /// Entries before each bin, `bins + 1` of them.
    start: Vec<u32>,
    entries: Vec<u32>,
}

impl PlainBins {
    /// The plain form of `entries` (bin `b` is `entries[start[b]..start[b + 1]]`), or `None`
    /// when it would take more than [`PLAIN_MAX_BYTES`].
    pub(crate) fn new_if_small(start: Vec<u32>, entries: Vec<u32>) -> Option<Self> {
        (entries.len() * 4 <= PLAIN_MAX_BYTES).then_some(Self { start, entries })
    }

    /// The plain form of a packed table, or `None` when it would take more than
    /// [`PLAIN_MAX_BYTES`].
    pub(crate) fn unpack_if_small(packed: &PackedBins, codes: &[u8]) -> Option<Self> {
        if packed.entry_count() * 4 > PLAIN_MAX_BYTES {
            return None;
        }
        let mut me = Self { start: Vec::with_capacity(packed.len() + 1), entries: Vec::new() };
        // Every id after a block's first takes a bit of the code at least: a table that claims
        // more than its code can hold (a damaged file) does not reserve it.
        me.entries.reserve(packed.entry_count().min(packed.blocks.len() + codes.len() * 8));
        me.start.push(0);
        for b in 0..packed.len() {
            packed.decode(codes, b, &mut me.entries);
            // A damaged code may decode short: offsets follow what was decoded.
            me.start.push(me.entries.len() as u32);
        }
        Some(me)
    }

    /// Bytes held.
    pub(crate) fn bytes(&self) -> usize {
        4 * (self.start.len() + self.entries.len())
    }

    fn run(&self, b: usize) -> &[u32] {
        let (s, e) = self.bounds(b);
        self.entries.get(s as usize..e as usize).unwrap_or_default()
    }

    /// Where bin `b`'s run starts and ends in the entries (empty past the last bin).
    fn bounds(&self, b: usize) -> (u32, u32) {
        match (self.start.get(b), self.start.get(b + 1)) {
            (Some(&s), Some(&e)) => (s, e),
            _ => (0, 0),
        }
    }
}

/// The bins a vote reads: plain words where the map keeps them, else the code.
#[derive(Clone, Copy)]
pub(crate) enum BinsView<'a> {
    /// Plain words.
    Plain(&'a PlainBins),
    /// The packed table and its code.
    Packed(&'a PackedBins, &'a [u8]),
}

impl BinsView<'_> {
    /// Appends the ids of each of `bins` in turn that lie in `ranges` (all of them for `None`)
    /// to `ids`, and after each bin the length of `ids` to `ends`: bin `n`'s ids are
    /// `ids[ends[n - 1]..ends[n]]`.
    ///
    /// Plain words of one range, a vote's case, are read in passes over all the bins: every
    /// bin's bounds, then a word in the middle of each run, then each run's search for the range,
    /// then the copy. Each pass's look-ups are independent of one another, so their waits for
    /// memory overlap, where bin after bin they would come one after the other (a vote's own time
    /// × 0.62–0.65 on the standard map: BENCHMARKS, "Votes that wait for memory together").
    pub(crate) fn gather(
        &self,
        bins: &[u32],
        ranges: Option<&[std::ops::Range<u32>]>,
        ids: &mut Vec<u32>,
        ends: &mut Vec<u32>,
    ) {
        match (self, ranges) {
            (Self::Plain(p), Some([range])) => {
                let mut bounds: Vec<(u32, u32)> = bins.iter().map(|&b| p.bounds(b as usize)).collect();
                let middle = |&(s, e): &(u32, u32)| p.entries.get((s as usize + e as usize) / 2).copied().unwrap_or(0);
                std::hint::black_box(bounds.iter().fold(0, |x, b| x ^ middle(b)));
                for b in bounds.iter_mut() {
                    let span = span_of(p.entries.get(b.0 as usize..b.1 as usize).unwrap_or_default(), range.clone());
                    *b = (b.0 + span.start as u32, b.0 + span.end as u32);
                }
                for &(s, e) in &bounds {
                    ids.extend_from_slice(p.entries.get(s as usize..e as usize).unwrap_or_default());
                    ends.push(ids.len() as u32);
                }
            }
            (Self::Packed(p, codes), Some([range])) => p.decode_range_each(codes, bins, range, ids, ends),
            _ => {
                let mut scratch = Vec::new();
                for &b in bins {
                    self.read(b as usize, ranges, &mut scratch, |run| ids.extend_from_slice(run));
                    ends.push(ids.len() as u32);
                }
            }
        }
    }

    /// Hands bin `b`'s ids, or those that lie in any of `ranges` (ascending, disjoint), to `f`
    /// in runs: plain words where they lie, the code decoded into `scratch` (cleared first).
    pub(crate) fn read(
        &self,
        b: usize,
        ranges: Option<&[std::ops::Range<u32>]>,
        scratch: &mut Vec<u32>,
        mut f: impl FnMut(&[u32]),
    ) {
        match (self, ranges) {
            (Self::Plain(p), None) => f(p.run(b)),
            (Self::Plain(p), Some(ranges)) => {
                let run = p.run(b);
                let (Some(first), Some(last)) = (ranges.first(), ranges.last()) else { return };
                let span = &run[span_of(run, first.start..last.end)];
                if ranges.len() == 1 {
                    f(span);
                    return;
                }
                // A region's many runs in one class: the few ids of the class's span, each looked
                // up among the runs, cost less than a search of the bin per run.
                scratch.clear();
                scratch.extend(span.iter().copied().filter(|&id| {
                    let k = ranges.partition_point(|r| r.end <= id);
                    ranges.get(k).is_some_and(|r| r.start <= id)
                }));
                f(scratch);
            }
            (Self::Packed(p, codes), ranges) => {
                scratch.clear();
                match ranges {
                    None => p.decode(codes, b, scratch),
                    Some(ranges) => p.decode_ranges(codes, b, ranges, scratch),
                }
                f(scratch);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Bins of sorted ids with repeats, small and huge gaps, and empty bins.
    fn bins() -> impl Strategy<Value = Vec<Vec<u32>>> {
        let bin = prop_oneof![
            Just(Vec::new()),
            prop::collection::vec(0u32..1000, 0..300),
            prop::collection::vec(0u32..40_000_000, 0..600),
            prop::collection::vec(prop_oneof![0u32..5, u32::MAX - 5..=u32::MAX], 0..200),
        ];
        prop::collection::vec(bin, 0..12).prop_map(|mut bins| {
            bins.iter_mut().for_each(|b| b.sort_unstable());
            bins
        })
    }

    fn packed(bins: &[Vec<u32>]) -> (PackedBins, Vec<u8>) {
        let mut start = vec![0u32];
        for b in bins {
            start.push(start[start.len() - 1] + b.len() as u32);
        }
        let flat: Vec<u32> = bins.concat();
        PackedBins::pack(&start, &flat).unwrap()
    }

    proptest! {
        /// Every bin decodes to its ids; a range decodes to the ids in it; the table checks.
        #[test]
        fn packing_round_trips(bins in bins(), lo in 0u32..50_000_000, len in 0u32..20_000_000) {
            let (p, codes) = packed(&bins);
            prop_assert!(p.check(codes.len(), usize::MAX).is_ok());
            prop_assert_eq!(p.entry_count(), bins.iter().map(Vec::len).sum::<usize>());
            for (b, ids) in bins.iter().enumerate() {
                let mut got = Vec::new();
                p.decode(&codes, b, &mut got);
                prop_assert_eq!(&got, ids);
                // Two ranges with a gap, and a third one far off.
                let hi = lo.saturating_add(len);
                let ranges = [lo..hi, hi.saturating_add(len / 3)..hi.saturating_add(len), u32::MAX - 3..u32::MAX];
                let mut got = Vec::new();
                p.decode_ranges(&codes, b, &ranges, &mut got);
                let want: Vec<u32> = ids.iter().copied().filter(|i| ranges.iter().any(|r| r.contains(i))).collect();
                prop_assert_eq!(got, want);
                // One range, a vote's case.
                let mut got = Vec::new();
                p.decode_ranges(&codes, b, &ranges[..1], &mut got);
                let want: Vec<u32> = ids.iter().copied().filter(|i| ranges[0].contains(i)).collect();
                prop_assert_eq!(got, want);
            }
        }

        /// The plain form reads the same ids as the code, whole bins and ranges.
        #[test]
        fn plain_and_packed_views_agree(bins in bins(), lo in 0u32..50_000_000, len in 0u32..20_000_000) {
            let (p, codes) = packed(&bins);
            let plain = PlainBins::unpack_if_small(&p, &codes).unwrap();
            let (a, b) = (BinsView::Packed(&p, &codes), BinsView::Plain(&plain));
            let ranges = [lo..lo.saturating_add(len), lo.saturating_add(len).saturating_add(7)..u32::MAX];
            let collect = |view: &BinsView, bin: usize, ranges: Option<&[std::ops::Range<u32>]>| {
                let (mut got, mut scratch) = (Vec::new(), Vec::new());
                view.read(bin, ranges, &mut scratch, |run| got.extend_from_slice(run));
                got
            };
            for bin in 0..bins.len() + 1 {
                prop_assert_eq!(collect(&a, bin, None), bins.get(bin).cloned().unwrap_or_default());
                prop_assert_eq!(collect(&a, bin, Some(&ranges)), collect(&b, bin, Some(&ranges)));
                prop_assert_eq!(collect(&a, bin, Some(&ranges[..1])), collect(&b, bin, Some(&ranges[..1])));
                prop_assert_eq!(collect(&a, bin, None), collect(&b, bin, None));
            }
        }

        /// Gathering many bins at once gives each bin's ids as reading it alone does, in both
        /// views, for one range (a vote's case, read in passes), several, or none; bins past
        /// the table read empty.
        #[test]
        fn gathered_bins_read_as_one_by_one(bins in bins(), order in prop::collection::vec(0u32..14, 0..40), lo in 0u32..50_000_000, len in 0u32..20_000_000) {
            let (p, codes) = packed(&bins);
            let plain = PlainBins::unpack_if_small(&p, &codes).unwrap();
            let ranges = [lo..lo.saturating_add(len), lo.saturating_add(len).saturating_add(7)..u32::MAX];
            for view in [BinsView::Packed(&p, &codes), BinsView::Plain(&plain)] {
                for ranges in [Some(&ranges[..1]), Some(&ranges[..]), None] {
                    let (mut ids, mut ends) = (Vec::new(), Vec::new());
                    view.gather(&order, ranges, &mut ids, &mut ends);
                    prop_assert_eq!(ends.len(), order.len());
                    let mut start = 0;
                    for (&bin, &end) in order.iter().zip(&ends) {
                        let (mut want, mut scratch) = (Vec::new(), Vec::new());
                        view.read(bin as usize, ranges, &mut scratch, |run| want.extend_from_slice(run));
                        prop_assert_eq!(&ids[start..end as usize], &want[..]);
                        start = end as usize;
                    }
                }
            }
        }

        /// A damaged or cut code decodes to something, without panicking or running away.
        #[test]
        fn damaged_codes_decode_without_panic(bins in bins(), flips in prop::collection::vec(any::<(usize, u8)>(), 0..8), cut in any::<usize>()) {
            let (p, mut codes) = packed(&bins);
            if !codes.is_empty() {
                for (at, x) in flips {
                    let n = codes.len();
                    codes[at % n] ^= x;
                }
                codes.truncate(cut % (codes.len() + 1));
            }
            for b in 0..bins.len() + 2 {
                let mut got = Vec::new();
                p.decode(&codes, b, &mut got);
                prop_assert!(got.len() <= p.entry_count());
                p.decode_ranges(&codes, b, &[10..1_000_000, 2_000_000..3_000_000], &mut got);
                p.decode_ranges(&codes, b, std::slice::from_ref(&(500_000..2_500_000)), &mut got);
            }
        }
    }

    #[test]
    fn typical_gaps_take_about_two_bytes() {
        // 2,000 ids a bin out of 30 million, as on a large map.
        let mut state = 12345u64;
        let mut bin: Vec<u32> = (0..2000)
            .map(|_| {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                ((state >> 33) % 30_000_000) as u32
            })
            .collect();
        bin.sort_unstable();
        let (p, codes) = packed(&[bin]);
        let bytes = codes.len() + p.table_bytes();
        assert!(bytes < 2000 * 21 / 10, "{bytes} bytes for 2,000 ids");
    }

    #[test]
    fn a_table_that_does_not_fit_its_code_is_refused() {
        let (mut p, codes) = packed(&[vec![1, 2, 3], vec![5; 300]]);
        assert!(p.check(codes.len(), 6).is_ok());
        assert!(p.check(codes.len(), 5).is_err(), "an id beyond the bases");
        assert!(p.check(0, 6).is_err(), "blocks beyond the code");
        p.bins[1].first_block = 0;
        assert!(p.check(codes.len(), 6).is_err(), "overlapping bins");
    }
}
