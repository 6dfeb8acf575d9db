//! The CSV tables the harness writes (`run`'s trips, steps and collisions, `eval`'s per-ω records and
//! fronts): one header line, then one line per row. Cells are numbers, booleans or names without commas.
//! [`write_output`] puts any of the harness's output files in place atomically.

use std::path::Path;

/// Writes `text` to `dir/name` atomically (temporary file, then rename): a reader, or a run killed
/// meanwhile, sees the old file or the new one, never part of one.
pub fn write_output(dir: &Path, name: &str, text: &str) -> Result<(), String> {
    let path = dir.join(name);
    rsu_runtime::onnx::write_atomically(&path, text.as_bytes()).map_err(|e| format!("writing {}: {e}", path.display()))
}

/// `header`, then `line(row)` for each of `rows`, each line ending in a newline.
pub fn csv<T>(header: &str, rows: impl IntoIterator<Item = T>, line: impl Fn(T) -> String) -> String {
    let mut text = format!("{header}\n");
    for row in rows {
        text += &line(row);
        text.push('\n');
    }
    text
}

#[cfg(test)]
mod tests {
    use super::csv;

    #[test]
    fn a_header_and_one_line_per_row() {
        assert_eq!(csv("a,b", [(1, 2), (3, 4)], |(a, b)| format!("{a},{b}")), "a,b\n1,2\n3,4\n");
        assert_eq!(csv("a,b", Vec::<(i32, i32)>::new(), |(a, b)| format!("{a},{b}")), "a,b\n");
    }
}
