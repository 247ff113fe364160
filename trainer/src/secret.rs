//! Job tokens, compared without leaking where they differ: the time of [`tokens_match`] depends
//! on the lengths only, not on how many leading bytes agree (an `==` on strings stops at the
//! first difference, which a peer timing its refusals could use to guess the token byte by byte).

/// Whether `given` equals `expected`, in time independent of their contents.
pub fn tokens_match(given: &str, expected: &str) -> bool {
    let (a, b) = (given.as_bytes(), expected.as_bytes());
    // Every byte of the longer one is visited whatever the lengths, and differences accumulate
    // with no early exit; `black_box` keeps the optimizer from turning the fold back into an
    // early-exit comparison.
    let n = a.len().max(b.len());
    let mut diff = (a.len() != b.len()) as u8;
    for i in 0..n {
        let (x, y) = (a.get(i).copied().unwrap_or(0), b.get(i).copied().unwrap_or(0));
        diff |= std::hint::black_box(x ^ y);
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::tokens_match;

    #[test]
    fn equal_tokens_match_and_any_difference_or_length_change_does_not() {
        assert!(tokens_match("t0k3n", "t0k3n"));
        assert!(tokens_match("", ""));
        for other in ["t0k3m", "T0k3n", "t0k3", "t0k3n\0", "", "x0k3n", "t0k3nn"] {
            assert!(!tokens_match(other, "t0k3n"), "{other:?}");
            assert!(!tokens_match("t0k3n", other), "{other:?}");
        }
    }
}
