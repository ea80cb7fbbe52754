//! The project's one text-table renderer, on [`comfy_table`]: every report that prints a table
//! (benchmarks, the fault matrix, the latency statistics, `aligndrive top --once`, parity and
//! comparison reports) builds a [`TextTable`] and prints it.
//!
//! Two styles:
//! * [`Style::Markdown`]: GitHub Markdown (`| a | b |`, a `|---|---:|` rule whose colons
//!   follow the column alignment), what README and docs paste;
//! * [`Style::Plain`]: aligned columns separated by two spaces, no borders, for terminals.
//!
//! Cells never wrap (the table is as wide as its content).

#![deny(missing_docs)]

use std::fmt;

use comfy_table::{CellAlignment, ContentArrangement, Table, presets};

/// How a table is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// GitHub Markdown, with alignment colons in the header rule.
    Markdown,
    /// Borderless aligned columns.
    Plain,
}

/// Horizontal alignment of a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    /// Left-aligned (the default; names).
    Left,
    /// Right-aligned (numbers).
    Right,
}

/// A table under construction; [`fmt::Display`] renders it.
#[derive(Debug)]
pub struct TextTable {
    table: Table,
    style: Style,
    align: Vec<Align>,
}

impl TextTable {
    /// A table of `style` with the column names `header`, every column left-aligned.
    pub fn new<I, S>(style: Style, header: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: fmt::Display,
    {
        let mut table = Table::new();
        match style {
            Style::Markdown => {
                table.load_style(presets::ASCII_MARKDOWN);
            }
            Style::Plain => {
                table.load_style(presets::NOTHING);
            }
        }
        table.set_content_arrangement(ContentArrangement::Disabled);
        let header: Vec<String> = header.into_iter().map(|h| h.to_string()).collect();
        let align = vec![Align::Left; header.len()];
        table.set_header(header);
        Self {
            table,
            style,
            align,
        }
    }

    /// A Markdown table (README / docs).
    pub fn markdown<I, S>(header: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: fmt::Display,
    {
        Self::new(Style::Markdown, header)
    }

    /// A borderless table (terminal output).
    pub fn plain<I, S>(header: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: fmt::Display,
    {
        Self::new(Style::Plain, header)
    }

    /// Right-aligns every column from `first` on (the numbers after the name columns).
    pub fn right_from(mut self, first: usize) -> Self {
        for i in first..self.align.len() {
            self.set_align(i, Align::Right);
        }
        self
    }

    /// Sets the alignment of column `i` (ignored for a column the header does not have).
    pub fn set_align(&mut self, i: usize, a: Align) {
        if let (Some(slot), Some(col)) = (self.align.get_mut(i), self.table.column_mut(i)) {
            *slot = a;
            col.set_cell_alignment(match a {
                Align::Left => CellAlignment::Left,
                Align::Right => CellAlignment::Right,
            });
        }
    }

    /// Appends one row (missing trailing cells are left empty).
    pub fn row<I, S>(&mut self, cells: I) -> &mut Self
    where
        I: IntoIterator<Item = S>,
        S: fmt::Display,
    {
        let cells: Vec<String> = cells.into_iter().map(|c| c.to_string()).collect();
        self.table.add_row(cells);
        self
    }

    /// Rows added so far.
    pub fn len(&self) -> usize {
        self.table.row_count()
    }

    /// Whether no row was added.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl fmt::Display for TextTable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let text = self.table.to_string();
        for (k, line) in text.lines().enumerate() {
            match self.style {
                // The header rule: one `---` (or `--:`) run per column, as GitHub reads it.
                Style::Markdown if k == 1 => {
                    let runs: Vec<String> = line
                        .trim_matches('|')
                        .split('|')
                        .zip(self.align.iter().chain(std::iter::repeat(&Align::Left)))
                        .map(|(run, a)| {
                            let n = run.len().max(3);
                            match a {
                                Align::Left => "-".repeat(n),
                                Align::Right => format!("{}:", "-".repeat(n - 1)),
                            }
                        })
                        .collect();
                    writeln!(f, "|{}|", runs.join("|"))?;
                }
                // comfy-table pads every cell with one space either side, borders blank.
                Style::Plain => writeln!(f, "{}", line.get(1..).unwrap_or("").trim_end())?,
                Style::Markdown => writeln!(f, "{line}")?,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markdown_has_one_rule_with_alignment_colons() {
        let mut t = TextTable::markdown(["stage", "p50 ms", "n"]).right_from(1);
        t.row(["perception", "12.5", "7"])
            .row(["drive_path", "3.25", "7"]);
        let s = t.to_string();
        let lines: Vec<&str> = s.lines().collect();
        assert_eq!(lines.len(), 4, "{s}");
        assert_eq!(lines[0], "| stage      | p50 ms | n |");
        assert_eq!(lines[1], "|------------|-------:|--:|");
        assert_eq!(lines[2], "| perception |   12.5 | 7 |");
        assert_eq!(lines[3], "| drive_path |   3.25 | 7 |");
        assert_eq!(t.len(), 2);
    }

    #[test]
    fn plain_columns_line_up_without_borders() {
        let mut t = TextTable::plain(["stage", "n"]).right_from(1);
        t.row(["perception", "12"]).row(["control", "3"]);
        let s = t.to_string();
        let lines: Vec<&str> = s.lines().collect();
        assert_eq!(
            lines,
            ["stage        n", "perception  12", "control      3"],
            "{s}"
        );
        assert!(!s.contains('|'));
    }

    #[test]
    fn a_short_row_leaves_its_last_cells_empty() {
        let mut t = TextTable::markdown(["a", "b"]);
        t.row(["x"]);
        assert!(
            t.to_string()
                .lines()
                .nth(2)
                .is_some_and(|l| l.starts_with("| x |"))
        );
        assert!(TextTable::plain(["a"]).is_empty());
    }
}
