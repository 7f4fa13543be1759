//! Self-contained HTML pages for a run's report, a sweep and a ULM
//! reconstruction: opened with a double click, they need no server and no
//! network. Figures are embedded (PNG as base64), text is escaped, and the
//! page carries its own small stylesheet.

use base64::Engine;
use std::fmt::Write as _;
use std::path::Path;

const STYLE: &str = "body{font:15px/1.45 system-ui,sans-serif;margin:2em auto;max-width:72em;padding:0 1em;color:#222}\
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd}\
table{border-collapse:collapse;margin:.5em 0}td,th{padding:.2em .7em;border-bottom:1px solid #e4e4e4;text-align:left;vertical-align:top}\
th{background:#f4f4f4}td.n{text-align:right;font-variant-numeric:tabular-nums}\
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{color:#555;font-size:.9em}\
pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.85em}.alarm{color:#b00}";

/// `text` safe inside HTML text and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A page being written.
pub struct Page {
    title: String,
    body: String,
}

impl Page {
    pub fn new(title: &str) -> Page {
        Page { title: title.to_string(), body: format!("<h1>{}</h1>\n", escape(title)) }
    }

    pub fn heading(&mut self, text: &str) -> &mut Page {
        let _ = writeln!(self.body, "<h2>{}</h2>", escape(text));
        self
    }

    pub fn paragraph(&mut self, text: &str) -> &mut Page {
        let _ = writeln!(self.body, "<p>{}</p>", escape(text));
        self
    }

    /// A table; cells that read as numbers are right-aligned.
    pub fn table(&mut self, header: &[&str], rows: &[Vec<String>]) -> &mut Page {
        self.body.push_str("<table><thead><tr>");
        for h in header {
            let _ = write!(self.body, "<th>{}</th>", escape(h));
        }
        self.body.push_str("</tr></thead><tbody>\n");
        for row in rows {
            self.body.push_str("<tr>");
            for cell in row {
                let numeric = !cell.is_empty() && cell.trim_start_matches(['-', '+']).chars().next().is_some_and(|c| c.is_ascii_digit());
                let _ = write!(self.body, "<td{}>{}</td>", if numeric { " class=\"n\"" } else { "" }, escape(cell));
            }
            self.body.push_str("</tr>\n");
        }
        self.body.push_str("</tbody></table>\n");
        self
    }

    /// Markdown as the project writes it (`#` headings, `|` tables,
    /// paragraphs, backquoted code): results.md and compare.md as a page.
    pub fn markdown(&mut self, md: &str) -> &mut Page {
        let mut table: Vec<Vec<String>> = Vec::new();
        let mut paragraph = String::new();
        let cells = |line: &str| line.trim().trim_matches('|').split('|').map(|c| c.trim().to_string()).collect::<Vec<_>>();
        let flush_table = |page: &mut Page, table: &mut Vec<Vec<String>>| {
            if !table.is_empty() {
                let header = table.remove(0);
                let rows: Vec<Vec<String>> = table.drain(..).filter(|r| !r.iter().all(|c| c.chars().all(|ch| ch == '-' || ch == ':'))).collect();
                page.table(&header.iter().map(String::as_str).collect::<Vec<_>>(), &rows);
            }
        };
        let flush_paragraph = |page: &mut Page, p: &mut String| {
            if !p.trim().is_empty() {
                let _ = writeln!(page.body, "<p>{}</p>", code_spans(&escape(p.trim())));
            }
            p.clear();
        };
        for line in md.lines() {
            let t = line.trim();
            if t.starts_with('|') {
                flush_paragraph(self, &mut paragraph);
                table.push(cells(t));
                continue;
            }
            flush_table(self, &mut table);
            if let Some(h) = t.strip_prefix('#') {
                flush_paragraph(self, &mut paragraph);
                let _ = writeln!(self.body, "<h2>{}</h2>", escape(h.trim_start_matches('#').trim()));
            } else if t.is_empty() {
                flush_paragraph(self, &mut paragraph);
            } else {
                paragraph.push_str(t);
                paragraph.push(' ');
            }
        }
        flush_table(self, &mut table);
        flush_paragraph(self, &mut paragraph);
        self
    }

    /// A PNG embedded in the page, with its caption. A figure that cannot
    /// be read says so in its place (the page is still written).
    pub fn image(&mut self, png: &Path, caption: &str) -> &mut Page {
        match std::fs::read(png) {
            Ok(bytes) if bytes.starts_with(b"\x89PNG") => {
                let data = base64::engine::general_purpose::STANDARD.encode(&bytes);
                let _ = writeln!(
                    self.body,
                    "<figure><img alt=\"{}\" src=\"data:image/png;base64,{data}\"><figcaption>{}</figcaption></figure>",
                    escape(caption),
                    escape(caption)
                );
            }
            Ok(_) => {
                let _ = writeln!(self.body, "<p class=\"alarm\">{}: not a PNG</p>", escape(&png.display().to_string()));
            }
            Err(e) => {
                let _ = writeln!(self.body, "<p class=\"alarm\">{}: {}</p>", escape(&png.display().to_string()), escape(&e.to_string()));
            }
        }
        self
    }

    /// A link to a file beside the page (a run's own report from a sweep).
    pub fn link(&mut self, href: &str, text: &str) -> &mut Page {
        let _ = writeln!(self.body, "<p><a href=\"{}\">{}</a></p>", escape(href), escape(text));
        self
    }

    /// Preformatted text folded under a summary (the whole report.json).
    pub fn details(&mut self, summary: &str, text: &str) -> &mut Page {
        let _ = writeln!(self.body, "<details><summary>{}</summary><pre>{}</pre></details>", escape(summary), escape(text));
        self
    }

    pub fn html(&self) -> String {
        format!(
            "<!doctype html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n{}</body>\n</html>\n",
            escape(&self.title),
            self.body
        )
    }

    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.html())
    }
}

/// `` `code` `` spans of escaped text as `<code>`.
fn code_spans(escaped: &str) -> String {
    let mut out = String::new();
    for (i, part) in escaped.split('`').enumerate() {
        if i % 2 == 1 {
            let _ = write!(out, "<code>{part}</code>");
        } else {
            out.push_str(part);
        }
    }
    out
}

/// A number for a table: a whole number as it is, else four significant
/// digits; "–" for none.
pub fn figure(v: Option<f64>) -> String {
    match v {
        // Counts as counts.
        Some(x) if x.is_finite() && x.fract() == 0.0 && x.abs() < 1e15 => format!("{x:.0}"),
        Some(x) if x.is_finite() => {
            if x.abs() >= 1e-3 && x.abs() < 1e5 {
                let digits = (4 - (x.abs().max(1e-300).log10().floor() as i32 + 1)).clamp(0, 6) as usize;
                format!("{x:.digits$}")
            } else {
                format!("{x:.3e}")
            }
        }
        _ => "–".to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped_so_a_name_cannot_become_markup() {
        let mut p = Page::new("run <b>&</b>");
        p.paragraph("a \"quoted\" <script>alert(1)</script>").table(&["k"], &[vec!["<img src=x onerror=1>".into()]]);
        let html = p.html();
        assert!(!html.contains("<script>") && !html.contains("<b>") && !html.contains("<img src=x"), "{html}");
        assert!(html.contains("&lt;script&gt;") && html.contains("run &lt;b&gt;&amp;&lt;/b&gt;"));
    }

    #[test]
    fn a_png_is_embedded_and_a_missing_one_is_named_in_its_place() {
        let dir = std::env::temp_dir().join(format!("tandem-html-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("a.png");
        crate::line_plot(
            &png,
            "t",
            "x",
            "y",
            &[crate::Series { name: "s".into(), points: vec![(0.0, 1.0), (1.0, 2.0)], colour: crate::PALETTE[0], markers: false }],
        )
        .unwrap();
        let mut p = Page::new("r");
        p.image(&png, "the plot").image(&dir.join("missing.png"), "gone");
        let html = p.html();
        let data = html.split("base64,").nth(1).unwrap().split('"').next().unwrap();
        let bytes = base64::engine::general_purpose::STANDARD.decode(data).unwrap();
        assert_eq!(bytes, std::fs::read(&png).unwrap(), "the page holds the PNG itself");
        assert!(html.contains("missing.png") && html.contains("class=\"alarm\""));
        assert!(!html.contains("http://") && !html.contains("https://"), "nothing from the network");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn markdown_tables_headings_and_paragraphs_become_html() {
        let mut p = Page::new("sweep");
        p.markdown("# Sweep a\n\nSome `code` text\nacross lines.\n\n| run | mm |\n| --- | --- |\n| fast | 0.012 |\n\n## Next\n");
        let html = p.html();
        assert!(html.contains("<h2>Sweep a</h2>") && html.contains("<h2>Next</h2>"));
        assert!(html.contains("<p>Some <code>code</code> text across lines.</p>"));
        assert!(html.contains("<th>run</th><th>mm</th>") && html.contains("<td>fast</td><td class=\"n\">0.012</td>"));
        assert!(!html.contains("---"), "the separator row is not a row");
    }

    #[test]
    fn figures_keep_four_significant_digits() {
        assert_eq!(figure(Some(0.012346)), "0.01235");
        assert_eq!(figure(Some(1234.6)), "1235");
        assert_eq!(figure(Some(0.0)), "0");
        assert_eq!(figure(Some(850.0)), "850");
        assert_eq!(figure(Some(2.5e-7)), "2.500e-7");
        assert_eq!(figure(None), "–");
        assert_eq!(figure(Some(f64::NAN)), "–");
    }
}
