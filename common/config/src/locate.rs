//! Finds the line of a dotted key (`section.key`) in TOML text, for error messages.

/// Returns the 1-based line on which `dotted` (`section.key` or `section.sub.key`) is assigned.
pub(crate) fn line_of_key(text: &str, dotted: &str) -> Option<usize> {
    let (section, key) = dotted.rsplit_once('.')?;
    let mut current = String::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(h) = line.strip_prefix('[') {
            current = h
                .trim_start_matches('[')
                .trim_end_matches(']')
                .trim()
                .to_string();
            continue;
        }
        if current == section
            && let Some((k, _)) = line.split_once('=')
            && k.trim() == key
        {
            return Some(i + 1);
        }
    }
    None
}

/// Returns the dotted key (`section.key`) assigned on 1-based `line`, if that line assigns one.
pub(crate) fn key_at_line(text: &str, line: usize) -> Option<String> {
    let mut current = String::new();
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim();
        if let Some(h) = l.strip_prefix('[') {
            current = h
                .trim_start_matches('[')
                .trim_end_matches(']')
                .trim()
                .to_string();
        } else if i + 1 == line {
            let (k, _) = l.split_once('=')?;
            let k = k.trim();
            return Some(if current.is_empty() {
                k.to_string()
            } else {
                format!("{current}.{k}")
            });
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::{key_at_line, line_of_key};

    #[test]
    fn finds_keys_per_section() {
        let t = "[a]\nx = 1\n[b]\nx = 2\n[b.c]\ny = 3\n";
        assert_eq!(line_of_key(t, "a.x"), Some(2));
        assert_eq!(line_of_key(t, "b.x"), Some(4));
        assert_eq!(line_of_key(t, "b.c.y"), Some(6));
        assert_eq!(line_of_key(t, "a.y"), None);
        assert_eq!(key_at_line(t, 4).as_deref(), Some("b.x"));
        assert_eq!(key_at_line(t, 3), None);
    }
}
