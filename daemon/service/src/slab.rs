//! A lock-free single-producer, single-consumer ring of records, each a
//! fixed-size head and a run of f32 whose width is fixed when the ring is
//! made (from the geometry): the RT thread's telemetry to the TRS thread,
//! and its DM commands to the embedded camera's thread, at any actuator
//! count. Pushing and popping neither allocate nor lock.
//!
//! Two rtrb rings in step: the heads, and the values, `records × width`
//! long. A record's values are committed before its head, so a consumer
//! that has a head has its values; every push and pop moves exactly one
//! width, so a record's values never wrap around the end of the ring.

/// The producer's end.
pub struct SlabProducer<H> {
    heads: rtrb::Producer<H>,
    values: rtrb::Producer<f32>,
    width: usize,
}

/// The consumer's end.
pub struct SlabConsumer<H> {
    heads: rtrb::Consumer<H>,
    values: rtrb::Consumer<f32>,
    width: usize,
}

/// A ring of `records` records of `width` values each (`width` may be 0).
pub fn slab<H: Copy>(records: usize, width: usize) -> (SlabProducer<H>, SlabConsumer<H>) {
    let (hp, hc) = rtrb::RingBuffer::new(records.max(1));
    let (vp, vc) = rtrb::RingBuffer::new((records.max(1) * width).max(1));
    (
        SlabProducer {
            heads: hp,
            values: vp,
            width,
        },
        SlabConsumer {
            heads: hc,
            values: vc,
            width,
        },
    )
}

/// The ring had no room: the record was not written.
#[derive(Debug, PartialEq, Eq)]
pub struct Full;

impl<H: Copy> SlabProducer<H> {
    pub fn width(&self) -> usize {
        self.width
    }

    /// Push one record whose values are `parts` one after another; they
    /// must add up to the ring's width (a programming error otherwise:
    /// the record is refused, as if the ring were full, and a debug build
    /// panics).
    pub fn push(&mut self, head: H, parts: &[&[f32]]) -> Result<(), Full> {
        let total: usize = parts.iter().map(|p| p.len()).sum();
        debug_assert_eq!(total, self.width, "a record of the wrong width");
        if total != self.width || self.heads.is_full() || self.values.slots() < self.width {
            return Err(Full);
        }
        if self.width > 0 {
            let mut chunk = self
                .values
                .write_chunk_uninit(self.width)
                .map_err(|_| Full)?;
            let (first, second) = chunk.as_mut_slices();
            debug_assert!(second.is_empty(), "records never wrap");
            let mut at = 0;
            for part in parts {
                for (slot, &v) in first[at..at + part.len()].iter_mut().zip(*part) {
                    slot.write(v);
                }
                at += part.len();
            }
            // SAFETY: all `width` slots were written above.
            unsafe { chunk.commit_all() };
        }
        self.heads.push(head).map_err(|_| Full)
    }
}

impl<H: Copy> SlabConsumer<H> {
    pub fn width(&self) -> usize {
        self.width
    }

    /// Records waiting.
    pub fn len(&self) -> usize {
        self.heads.slots()
    }

    pub fn is_empty(&self) -> bool {
        self.heads.is_empty()
    }

    /// Take the oldest record, handing its head and values to `f`; None
    /// when the ring is empty.
    pub fn pop<R>(&mut self, f: impl FnOnce(&H, &[f32]) -> R) -> Option<R> {
        let head = self.heads.pop().ok()?;
        if self.width == 0 {
            return Some(f(&head, &[]));
        }
        let chunk = self
            .values
            .read_chunk(self.width)
            .expect("a record's values are committed before its head");
        let (first, second) = chunk.as_slices();
        debug_assert!(second.is_empty(), "records never wrap");
        let r = f(&head, first);
        chunk.commit_all();
        Some(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records go through in order with their values, around the ring many
    /// times; a full ring refuses a record and loses none of those it holds.
    #[test]
    fn records_cross_in_order_with_their_values() {
        let width = 7;
        let (mut p, mut c) = slab::<u64>(3, width);
        let values =
            |k: u64| -> Vec<f32> { (0..width).map(|i| (k * 100 + i as u64) as f32).collect() };
        let mut next = 0u64;
        for round in 0..20u64 {
            // Fill (1, 2 or 3 records), then one more is refused.
            let n = round % 3 + 1;
            for k in next..next + n {
                let v = values(k);
                assert_eq!(p.push(k, &[&v[..2], &v[2..]]), Ok(()));
            }
            if n == 3 {
                assert_eq!(p.push(99, &[&values(99)]), Err(Full));
            }
            assert_eq!(c.len(), n as usize);
            for k in next..next + n {
                let got = c.pop(|h, v| (*h, v.to_vec())).expect("a record waits");
                assert_eq!(got, (k, values(k)));
            }
            assert!(c.pop(|_, _| ()).is_none());
            next += n;
        }
    }

    #[test]
    #[cfg(not(debug_assertions))]
    fn a_record_of_the_wrong_width_is_refused() {
        let (mut p, mut c) = slab::<u8>(4, 3);
        assert_eq!(p.push(1, &[&[1.0, 2.0]]), Err(Full));
        assert!(c.pop(|_, _| ()).is_none());
    }
}
