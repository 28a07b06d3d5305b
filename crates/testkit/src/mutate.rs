//! Mutations of a valid message, as a misbehaving client sends them: random bytes,
//! truncations, one-character edits, and numbers replaced by NaN, 1e999 or their
//! negative. Seeded, so a failing run can be repeated.

/// A small, seeded generator (xorshift64*): enough for choosing mutations.
pub struct Mutator {
    state: u64,
}

impl Mutator {
    pub fn new(seed: u64) -> Mutator {
        Mutator { state: seed.max(1) }
    }

    fn next(&mut self) -> u64 {
        let mut x = self.state;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.state = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    /// One mutation of `valid` (a JSON text).
    pub fn mutate(&mut self, valid: &str) -> Vec<u8> {
        let bytes = valid.as_bytes();
        match self.below(5) {
            0 => (0..self.below(512) + 1)
                .map(|_| self.next() as u8)
                .collect(),
            1 => bytes[..self.below(bytes.len())].to_vec(),
            2 => {
                let mut b = bytes.to_vec();
                let i = self.below(b.len());
                b[i] = b" {}[]\",:0123456789.eE-+nulltrue"[self.below(31)];
                b
            }
            _ => self.substitute_number(valid).into_bytes(),
        }
    }

    /// `valid` with one of its numbers replaced by NaN, 1e999, -1e999 or its negative.
    fn substitute_number(&mut self, valid: &str) -> String {
        let starts: Vec<usize> = valid
            .char_indices()
            .filter(|&(i, c)| {
                (c.is_ascii_digit() || c == '-')
                    && valid[..i]
                        .chars()
                        .last()
                        .is_some_and(|p| matches!(p, ':' | '[' | ',' | ' '))
            })
            .map(|(i, _)| i)
            .collect();
        if starts.is_empty() {
            return valid.to_string();
        }
        let at = starts[self.below(starts.len())];
        let end = valid[at..]
            .find(|c: char| !(c.is_ascii_digit() || matches!(c, '-' | '+' | '.' | 'e' | 'E')))
            .map_or(valid.len(), |n| at + n);
        let number = &valid[at..end];
        let with = match self.below(4) {
            0 => "NaN".to_string(),
            1 => "1e999".to_string(),
            2 => "-1e999".to_string(),
            _ => match number.strip_prefix('-') {
                Some(positive) => positive.to_string(),
                None => format!("-{number}"),
            },
        };
        format!("{}{with}{}", &valid[..at], &valid[end..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_differ_from_the_original_and_repeat_with_the_seed() {
        let valid = r#"{"a": [1.5, -2, 3e2], "b": "x", "c": 7}"#;
        let (mut m, mut again) = (Mutator::new(7), Mutator::new(7));
        let mut changed = 0;
        for _ in 0..1000 {
            let a = m.mutate(valid);
            assert_eq!(a, again.mutate(valid));
            changed += usize::from(a != valid.as_bytes());
        }
        assert!(changed > 900, "{changed} of 1000 changed");
        let s = Mutator::new(3).substitute_number(valid);
        assert_ne!(s, valid);
    }
}
