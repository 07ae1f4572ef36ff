//! The output-field tables of `docs/cli.md`, printed by `--help`. The page is the one
//! source of the field names: the binary carries it and renders its tables for the
//! terminal, and the test suite holds the JSON and NPZ writers to the same tables.

/// The CLI reference page, compiled in.
const CLI_MD: &str = include_str!("../cli.md");

/// The fields of the main command's output.
pub const OUTPUT: &str = "output-fields";
/// The fields `match` writes in addition.
pub const MATCH: &str = "match-fields";

/// The table rows between `<!-- NAME:begin -->` and `<!-- NAME:end -->`, header and
/// separator dropped, each row split into its trimmed cells (no cell holds a `|`).
fn rows(name: &str) -> Vec<Vec<&'static str>> {
    let begin = format!("<!-- {name}:begin -->");
    let end = format!("<!-- {name}:end -->");
    let Some(start) = CLI_MD.find(&begin) else {
        return Vec::new();
    };
    let body = &CLI_MD[start + begin.len()..];
    let body = &body[..body.find(&end).unwrap_or(body.len())];
    body.lines()
        .map(str::trim)
        .filter(|l| l.starts_with('|'))
        .skip(2)
        .map(|l| l.trim_matches('|').split('|').map(str::trim).collect())
        .collect()
}

/// One table as plain text for the terminal: `JSON / NPZ NPZ-NAME SHAPE (present): meaning`.
pub fn help(name: &str, title: &str) -> String {
    let plain = |c: &str| c.replace('`', "");
    let mut s = format!("{title}\n");
    for r in rows(name) {
        let [json, npz, shape, present, meaning] = r[..] else {
            continue;
        };
        let (names, only) = if npz == "—" {
            (plain(json), ", JSON only")
        } else if plain(json) == plain(npz) {
            (plain(json), "")
        } else {
            (format!("{} / NPZ {}", plain(json), plain(npz)), "")
        };
        let shape = if shape.is_empty() {
            String::new()
        } else {
            format!(" {}", plain(shape))
        };
        s.push_str(&format!(
            "  {names}{shape} ({present}{only}): {}\n",
            plain(meaning)
        ));
    }
    s
}
