//! Damaging inputs for the property tests of the readers (config files,
//! filter files, recordings): a small deterministic generator and the byte
//! edits a bad disk, a cut copy or a stray editor make.

/// xorshift64: the same damage every run, no dependency.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.max(1))
    }

    /// A number below `n` (0 when n = 0).
    pub fn below(&mut self, n: usize) -> usize {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 % n.max(1) as u64) as usize
    }
}

/// One to three edits within the first `reach` bytes: a byte changed to one
/// of `alphabet` (any byte when empty), a run of up to 64 removed, a byte
/// inserted, the file cut there, or a run of up to 80 repeated.
pub fn damage(bytes: &mut Vec<u8>, reach: usize, alphabet: &[u8], rng: &mut Rng) {
    let byte = |rng: &mut Rng| {
        if alphabet.is_empty() {
            rng.below(256) as u8
        } else {
            alphabet[rng.below(alphabet.len())]
        }
    };
    for _ in 0..1 + rng.below(3) {
        let at = rng.below(reach.min(bytes.len()));
        match rng.below(5) {
            0 if at < bytes.len() => bytes[at] = byte(rng),
            1 => {
                let end = (at + rng.below(64)).min(bytes.len());
                bytes.drain(at..end);
            }
            2 => bytes.insert(at, byte(rng)),
            3 => bytes.truncate(at),
            _ => {
                let end = (at + rng.below(80)).min(bytes.len());
                let piece = bytes[at..end].to_vec();
                bytes.splice(at..at, piece);
            }
        }
    }
}

/// Read damaged input `name` with `read` (test case `case`): a panic fails
/// the test, an error must name `name` (its `{:#}` form, the whole chain),
/// and a value must pass `ok`.
pub fn assert_read<T, E: std::fmt::Display>(
    case: &str,
    name: &str,
    read: impl FnOnce() -> Result<T, E> + std::panic::UnwindSafe,
    ok: impl FnOnce(&T),
) {
    match std::panic::catch_unwind(read) {
        Err(_) => panic!("{case}: the reader panicked"),
        Ok(Ok(v)) => ok(&v),
        Ok(Err(e)) => {
            let e = format!("{e:#}");
            assert!(
                e.contains(name),
                "{case}: the error does not name {name}: {e}"
            );
        }
    }
}
