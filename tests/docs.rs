//! Every section sign in the repository names a section that exists: "algorithms" followed by a section
//! number is a heading of docs/algorithms.md, "environments" one of docs/environments.md, "paper" one of the
//! paper's sections (listed below from its table of contents), and "item K" after section 9 of the
//! algorithms one of its numbered pitfalls. Inside those two documents a bare number refers to the document itself; anywhere else a
//! bare one fails, since a reader could not tell which document it means. (This file writes the sign as
//! `SIGN` so that it does not scan its own patterns.)

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

const SIGN: char = '\u{a7}';

/// The paper's numbered sections and subsections (Jeen, Bewley and Cullen, RLC 2025): 1 Introduction,
/// 2 Related Work (2.1, 2.2), 3 Preliminaries, 4 Zero-Shot RL Under Partial Observability (4.1-4.3),
/// 5 Experiments (5.1-5.3), 6 Discussion and Limitations (6.1, 6.2), 7 Conclusion.
const PAPER: &[&str] = &[
    "1", "2", "2.1", "2.2", "3", "4", "4.1", "4.2", "4.3", "5", "5.1", "5.2", "5.3", "6", "6.1",
    "6.2", "7",
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The section numbers of a document's headings (`## 2. FB` gives 2, `### 2.1 Networks` gives 2.1), and
/// the numbered items (`1.` … at a line's start) under its section 9.
fn sections(doc: &str) -> (BTreeSet<String>, BTreeSet<u32>) {
    let (mut secs, mut items) = (BTreeSet::new(), BTreeSet::new());
    let mut in_nine = false;
    for line in doc.lines() {
        if let Some(rest) = line.strip_prefix('#') {
            let title = rest.trim_start_matches('#').trim();
            let num: String = title
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect();
            let num = num.trim_end_matches('.').to_string();
            in_nine = num == "9";
            if !num.is_empty() {
                secs.insert(num);
            }
        } else if in_nine {
            let digits: String = line.chars().take_while(|c| c.is_ascii_digit()).collect();
            if !digits.is_empty() && line[digits.len()..].starts_with(". ") {
                items.insert(digits.parse().unwrap());
            }
        }
    }
    (secs, items)
}

/// A file's text with comment markers dropped and lines joined, so that a reference broken across comment
/// lines reads as one. Returns the text and, per character offset, its 1-based line.
fn flatten(text: &str) -> (Vec<char>, Vec<usize>) {
    let (mut out, mut line_of) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        let mut l = line.trim_start();
        for marker in ["//!", "///", "//", "#", "*"] {
            if let Some(rest) = l.strip_prefix(marker) {
                l = rest;
                break;
            }
        }
        for c in l.chars().chain(std::iter::once(' ')) {
            out.push(c);
            line_of.push(i + 1);
        }
    }
    (out, line_of)
}

/// The number after a section sign at `at` (digits and inner dots), and where it ends.
fn number_at(t: &[char], at: usize) -> Option<(String, usize)> {
    let mut end = at + 1;
    while end < t.len()
        && (t[end].is_ascii_digit()
            || (t[end] == '.' && t.get(end + 1).is_some_and(|c| c.is_ascii_digit())))
    {
        end += 1;
    }
    (end > at + 1).then(|| (t[at + 1..end].iter().collect(), end))
}

/// The unresolved references of one file. A reference's document is the word before it, or, in a list
/// (`algorithms A, B and C`, `A–B`, `A/B`), the document of the reference the list continues.
fn problems_in(file: &str, text: &str, docs: &Docs) -> Vec<String> {
    let own = match file {
        "docs/algorithms.md" => Some("algorithms"),
        "docs/environments.md" => Some("environments"),
        _ => None,
    };
    let (t, line_of) = flatten(text);
    let mut bad = Vec::new();
    let mut prev: Option<(usize, &'static str)> = None; // end of the last reference and its document
    for at in (0..t.len()).filter(|&i| t[i] == SIGN) {
        let Some((num, end)) = number_at(&t, at) else {
            bad.push(format!(
                "{file}:{}: a section sign without a number",
                line_of[at]
            ));
            continue;
        };
        let before: String = t[at.saturating_sub(16)..at].iter().collect();
        let named = ["algorithms", "environments", "paper"]
            .into_iter()
            .find(|w| before.trim_end().ends_with(w) && before.ends_with(char::is_whitespace));
        let listed = prev.and_then(|(p_end, doc)| {
            let gap: String = t[p_end..at].iter().collect();
            // `A item K, B`: the item belongs to A.
            let gap = match gap.strip_prefix(" item ") {
                Some(rest) => rest
                    .trim_start_matches(|c: char| c.is_ascii_digit())
                    .to_string(),
                None => gap,
            };
            [",", "and", ", and", "or", "–", "-", "/", ""]
                .contains(&gap.trim())
                .then_some(doc)
        });
        let doc = named.or(listed).or(own);
        let Some(doc) = doc else {
            bad.push(format!(
                "{file}:{}: {SIGN}{num} names no document (write \"algorithms {SIGN}{num}\", \"environments {SIGN}{num}\" or \"paper {SIGN}{num}\")",
                line_of[at]
            ));
            prev = None;
            continue;
        };
        let known = match doc {
            "algorithms" => docs.algorithms.contains(&num),
            "environments" => docs.environments.contains(&num),
            _ => PAPER.contains(&num.as_str()),
        };
        if !known {
            bad.push(format!(
                "{file}:{}: {doc} {SIGN}{num} is no section of it",
                line_of[at]
            ));
        }
        // Section 9 of the algorithms with "item K": K must be one of its pitfalls.
        let after: String = t[end..(end + 12).min(t.len())].iter().collect();
        if doc == "algorithms" && num == "9" {
            if let Some(rest) = after.strip_prefix(" item ") {
                let k: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
                if !k.parse().is_ok_and(|k: u32| docs.items.contains(&k)) {
                    bad.push(format!(
                        "{file}:{}: algorithms {SIGN}9 has no item {k}",
                        line_of[at]
                    ));
                }
            }
        }
        prev = Some((end, doc));
    }
    bad
}

struct Docs {
    algorithms: BTreeSet<String>,
    environments: BTreeSet<String>,
    items: BTreeSet<u32>,
}

fn docs() -> Docs {
    let read =
        |p: &str| std::fs::read_to_string(root().join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    let (algorithms, items) = sections(&read("docs/algorithms.md"));
    let (environments, _) = sections(&read("docs/environments.md"));
    Docs {
        algorithms,
        environments,
        items,
    }
}

/// Text files of the repository that may cite sections: sources, tests, benchmarks, scripts, configs,
/// sweeps, docs and the README (not build outputs, fixtures, results or data).
fn cited_files() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().to_string();
            if p.is_dir() {
                if ![
                    "target",
                    "fixtures",
                    ".git",
                    "results",
                    "datasets",
                    "node_modules",
                ]
                .contains(&name.as_str())
                {
                    walk(&p, out);
                }
            } else if [".rs", ".md", ".py", ".sh", ".toml"]
                .iter()
                .any(|x| name.ends_with(x))
            {
                out.push(p);
            }
        }
    }
    let mut out = vec![root().join("README.md")];
    for d in [
        "src", "tests", "benches", "scripts", "configs", "sweeps", "docs", ".ci",
    ] {
        walk(&root().join(d), &mut out);
    }
    out.sort();
    out
}

#[test]
fn the_headings_are_read() {
    let d = docs();
    // Direct facts of the two documents as written: FB is section 2 with nine subsections, HILP-M is 5.10,
    // the pitfalls run 1..=21, the environments end at 12.
    for s in ["0", "1", "1.6", "2", "2.9", "3", "4.8", "5.10", "10"] {
        assert!(
            d.algorithms.contains(s),
            "algorithms {s}: {:?}",
            d.algorithms
        );
    }
    assert!(!d.algorithms.contains("2.10") && !d.algorithms.contains("11"));
    assert_eq!(d.items, (1..=21).collect());
    for s in [
        "1.2", "1.3", "1.4", "2", "5.1", "6.1", "6.2", "7", "8.2", "9", "10", "12",
    ] {
        assert!(d.environments.contains(s), "environments {s}");
    }
}

#[test]
fn a_reference_without_a_document_or_section_is_caught() {
    let d = docs();
    let s = SIGN;
    let cases = [
        (format!("// the loss ({s}2.3)"), 1),
        (format!("// algorithms {s}2.3, {s}2.4 and {s}4.8"), 0),
        (format!("// algorithms {s}2.11"), 1),
        (format!("// environments {s}9, paper {s}5.3"), 0),
        (format!("// paper {s}8"), 1),
        (
            format!("// algorithms {s}9 item 21; algorithms {s}9 item 22"),
            1,
        ),
        (
            format!("/// across lines: algorithms\n/// {s}5.2 windows"),
            0,
        ),
        (format!("# in a config: environments {s}10"), 0),
        (format!("{s} alone"), 1),
    ];
    for (text, n) in cases {
        let got = problems_in("src/x.rs", &text, &d);
        assert_eq!(got.len(), n, "{text:?}: {got:?}");
    }
    // Inside docs/algorithms.md a bare number is its own section.
    assert!(problems_in("docs/algorithms.md", &format!("see {s}2.3"), &d).is_empty());
    assert_eq!(
        problems_in("docs/environments.md", &format!("see {s}5.10"), &d).len(),
        1
    );
}

#[test]
fn every_section_sign_in_the_repository_resolves() {
    let d = docs();
    let mut bad = Vec::new();
    let files = cited_files();
    let mut refs = 0;
    for path in &files {
        let Ok(text) = std::fs::read_to_string(path) else {
            continue;
        };
        refs += text.matches(SIGN).count();
        let rel = path
            .strip_prefix(root())
            .unwrap()
            .to_string_lossy()
            .replace('\\', "/");
        bad.extend(problems_in(&rel, &text, &d));
    }
    assert!(
        refs > 200,
        "only {refs} references found in {} files: is the walk right?",
        files.len()
    );
    assert!(
        bad.is_empty(),
        "{} unresolved references:\n{}",
        bad.len(),
        bad.join("\n")
    );
}
