//! The GPT-2 pre-tokenizer's split of a text into words, and the byte-level alphabet.

use super::{OnceLock, SysRegex};

/// GPT-2's byte ↔ character table, which the ByteLevel pre-tokenizer and decoder use: printable
/// bytes stand for themselves, the others are shifted to U+0100 and up.
pub(crate) fn byte_level_chars() -> [char; 256] {
    let mut table = ['\0'; 256];
    let mut shifted = 0u32;
    for b in 0..=255u8 {
        let keeps = matches!(b, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF);
        let cp = if keeps {
            u32::from(b)
        } else {
            shifted += 1;
            255 + shifted
        };
        // Every value is below U+0144, far from the surrogates.
        table[usize::from(b)] = char::from_u32(cp).unwrap_or('\0');
    }
    table
}

/// The character classes of the GPT-2 split: `\p{L}`, `\p{N}`, `\s` and the rest.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Class {
    Other,
    Letter,
    Number,
    Space,
}

const CLASSES: [Class; 4] = [Class::Other, Class::Letter, Class::Number, Class::Space];

/// Oniguruma's own Unicode tables (the regex engine `tokenizers` splits with), so the classes
/// cannot drift from it with a Unicode version.
fn class_patterns() -> &'static [(Class, SysRegex); 3] {
    static PATTERNS: OnceLock<[(Class, SysRegex); 3]> = OnceLock::new();
    PATTERNS.get_or_init(|| {
        let re = |p: &str| match SysRegex::new(p) {
            Ok(r) => r,
            // The three patterns are constants that Oniguruma has always accepted.
            Err(e) => panic!("oniguruma rejects {p}: {e}"),
        };
        [
            (Class::Letter, re(r"\p{L}+")),
            (Class::Number, re(r"\p{N}+")),
            (Class::Space, re(r"\s+")),
        ]
    })
}

/// Classes of the Basic Multilingual Plane, one byte each, found by running the patterns once
/// over all of it; the astral planes (which a FAST vocabulary cannot spell) ask the engine.
fn bmp_classes() -> &'static [u8] {
    static TABLE: OnceLock<Vec<u8>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let text: String = (0..0x1_0000u32).filter_map(char::from_u32).collect();
        let mut table = vec![Class::Other as u8; 0x1_0000];
        for (class, re) in class_patterns() {
            for (start, end) in re.find_iter(&text) {
                for c in text[start..end].chars() {
                    table[c as usize] = *class as u8;
                }
            }
        }
        table
    })
}

#[cfg(test)]
pub(super) fn class_of(cp: u32) -> Class {
    class_in(bmp_classes(), cp)
}

#[inline]
fn class_in(bmp: &[u8], cp: u32) -> Class {
    if let Some(&c) = bmp.get(cp as usize) {
        return CLASSES[usize::from(c)];
    }
    astral_class(cp)
}

#[cold]
fn astral_class(cp: u32) -> Class {
    let Some(ch) = char::from_u32(cp) else {
        return Class::Other;
    };
    let s = ch.to_string();
    class_patterns()
        .iter()
        .find(|(_, re)| re.find_iter(&s).next().is_some())
        .map_or(Class::Other, |(class, _)| *class)
}

/// The pre-tokens of `cps` under the GPT-2 pattern
/// `'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+`, matched
/// leftmost-first as Oniguruma does, as `(start, end)` ranges that tile `cps`.
pub(crate) fn split(cps: &[u32], mut word: impl FnMut(usize, usize)) {
    let n = cps.len();
    let bmp = bmp_classes();
    let class = |i: usize| class_in(bmp, cps[i]);
    let run = |mut i: usize, c: Class| {
        while i < n && class(i) == c {
            i += 1;
        }
        i
    };
    let mut p = 0;
    while p < n {
        let c = cps[p];
        let at = |i: usize| cps.get(p + i).copied().unwrap_or(0);
        // 's 't 'm 'd, then 're 've 'll (ASCII only, case-sensitive).
        let contraction = match (c, at(1), at(2)) {
            (0x27, 0x73 | 0x74 | 0x6D | 0x64, _) => 2,
            (0x27, 0x72 | 0x76, 0x65) | (0x27, 0x6C, 0x6C) => 3,
            _ => 0,
        };
        let end = if contraction > 0 {
            p + contraction
        } else {
            match class(p) {
                Class::Space => {
                    // ` ?X+` with X the next character's class, when a space precedes it.
                    let next = (c == 0x20 && p + 1 < n).then(|| class(p + 1));
                    if let Some(k @ (Class::Letter | Class::Number | Class::Other)) = next {
                        run(p + 1, k)
                    } else {
                        let q = run(p, Class::Space);
                        // `\s+(?!\S)` gives the last space to the word that follows.
                        if q == n || q - p == 1 {
                            q
                        } else {
                            q - 1
                        }
                    }
                }
                k => run(p, k),
            }
        };
        word(p, end);
        p = end;
    }
}
