//! The report page. Everything from the run (stage names, warnings, frame
//! and view names, reasons, CSV fields) goes through [`escape`]; the only
//! `src` attributes are the figures' file names relative to the page, which
//! [`super`] wrote beside it. A Content-Security-Policy that allows no
//! script at all backs the escaping up.

use std::fmt::Write as _;

use super::collect::{RunInfo, StageState};
use super::renders::RenderGrid;

/// HTML-escape text for an element's content or a quoted attribute value.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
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

/// One piece of a section.
#[derive(Debug, Clone)]
pub enum Block {
    /// An image beside the page (`file` relative to it) with its caption.
    Figure {
        file: String,
        caption: String,
    },
    /// A paragraph; `problem` marks what could not be shown.
    Note {
        text: String,
        problem: bool,
    },
    Table {
        caption: String,
        header: Vec<String>,
        rows: Vec<Vec<String>>,
    },
    Renders(RenderGrid),
}

#[derive(Debug, Clone)]
pub struct Section {
    pub id: &'static str,
    pub title: String,
    pub blocks: Vec<Block>,
}

const STYLE: &str = "body{font-family:sans-serif;margin:1.5em auto;max-width:1500px;padding:0 1em;color:#222}\
h1{margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}\
table{border-collapse:collapse;font-size:.9em}td,th{border:1px solid #ccc;padding:.25em .5em;vertical-align:top}\
th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}\
tr.bad td{background:#fdecea}.problems{background:#fdecea;border:1px solid #e0a0a0;padding:.5em 1em}\
p.problem{color:#a01010}figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}\
figcaption{font-size:.9em;color:#444;max-width:1200px}table.renders img{max-width:360px;display:block}\
code{background:#f4f4f4;padding:0 .2em}details{margin:.3em 0}";

/// Warnings shown per stage; the rest are counted (the full list is in its stage.json).
const WARNINGS_SHOWN: usize = 40;

fn mib(bytes: u64) -> String {
    format!("{:.1}", bytes as f64 / (1u64 << 20) as f64)
}

fn mb(bytes: u64) -> String {
    format!("{:.2}", bytes as f64 / 1e6)
}

/// A count's value as text (strings without their JSON quotes).
fn value_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn stage_table(s: &mut String, info: &RunInfo) {
    s.push_str(
        "<table id=\"stages\"><tr><th>stage</th><th>status</th><th>seconds</th>\
         <th>peak device MiB</th><th>host waits</th><th>submissions</th><th>dispatches</th>\
         <th>MB up</th><th>MB back</th><th>modelled GPU s</th><th>warnings</th></tr>\n",
    );
    for e in &info.stages {
        let name = escape(&e.name);
        let status = escape(&e.status());
        match e.record() {
            Some(r) => {
                let t = &r.gpu_traffic;
                let bad = if matches!(e.state, StageState::Failed { .. }) {
                    " class=\"bad\""
                } else {
                    ""
                };
                let _ = writeln!(
                    s,
                    "<tr{bad}><td>{name}</td><td>{status}</td><td class=\"num\">{:.2}</td>\
                     <td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>\
                     <td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>\
                     <td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
                    r.seconds,
                    mib(r.peak_device_bytes),
                    t.host_waits,
                    t.submissions,
                    t.dispatches,
                    mb(t.bytes_uploaded),
                    mb(t.bytes_read_back),
                    r.modelled_gpu_seconds
                        .map_or("-".to_string(), |v| format!("{v:.3}")),
                    r.warnings.len()
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "<tr class=\"bad\"><td>{name}</td><td>{status}</td><td colspan=\"9\">{}</td></tr>",
                    escape(&e.problem().unwrap_or_default())
                );
            }
        }
    }
    s.push_str("</table>\n");
}

/// The gate's decisions: any stage that records a `decision` or `gate_decision`.
fn decisions(s: &mut String, info: &RunInfo) {
    let mut items = Vec::new();
    for e in &info.stages {
        let Some(r) = e.record() else { continue };
        let decision = r.counts.get("decision").or(r.counts.get("gate_decision"));
        if let Some(d) = decision {
            let reason = r.counts.get("gate_reason").map(value_text);
            items.push(format!(
                "<li><b>{}</b>: {}{}</li>",
                escape(&e.name),
                escape(&value_text(d)),
                reason.map_or(String::new(), |r| format!(" — {}", escape(&r)))
            ));
        }
    }
    if items.is_empty() {
        s.push_str("<p>No stage recorded a gate decision.</p>\n");
    } else {
        let _ = writeln!(s, "<ul id=\"decisions\">{}</ul>", items.join(""));
    }
}

fn warnings(s: &mut String, info: &RunInfo) {
    let mut any = false;
    for e in &info.stages {
        let Some(r) = e.record() else { continue };
        if r.warnings.is_empty() {
            continue;
        }
        any = true;
        let _ = write!(
            s,
            "<details open><summary><b>{}</b>: {} warning{}</summary><ul class=\"warnings\">",
            escape(&e.name),
            r.warnings.len(),
            if r.warnings.len() == 1 { "" } else { "s" }
        );
        for w in r.warnings.iter().take(WARNINGS_SHOWN) {
            let _ = write!(s, "<li>{}</li>", escape(w));
        }
        if r.warnings.len() > WARNINGS_SHOWN {
            let _ = write!(
                s,
                "<li>… and {} more (all in {}/stage.json)</li>",
                r.warnings.len() - WARNINGS_SHOWN,
                escape(&e.name)
            );
        }
        s.push_str("</ul></details>\n");
    }
    if !any {
        s.push_str("<p>No warnings.</p>\n");
    }
}

fn counts(s: &mut String, info: &RunInfo) {
    for e in &info.stages {
        let Some(r) = e.record() else { continue };
        let _ = write!(
            s,
            "<details><summary>{} ({} counts)</summary><table>",
            escape(&e.name),
            r.counts.len()
        );
        for (k, v) in &r.counts {
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td></tr>",
                escape(k),
                escape(&value_text(v))
            );
        }
        s.push_str("</table></details>\n");
    }
}

fn block(s: &mut String, b: &Block) {
    match b {
        Block::Figure { file, caption } => {
            let _ = writeln!(
                s,
                "<figure><img src=\"{}\" alt=\"{}\"><figcaption>{}</figcaption></figure>",
                escape(file),
                escape(caption),
                escape(caption)
            );
        }
        Block::Note { text, problem } => {
            let _ = writeln!(
                s,
                "<p{}>{}</p>",
                if *problem { " class=\"problem\"" } else { "" },
                escape(text)
            );
        }
        Block::Table {
            caption,
            header,
            rows,
        } => {
            let _ = write!(s, "<table><caption>{}</caption><tr>", escape(caption));
            for h in header {
                let _ = write!(s, "<th>{}</th>", escape(h));
            }
            s.push_str("</tr>");
            for r in rows {
                s.push_str("<tr>");
                for f in r {
                    let _ = write!(s, "<td>{}</td>", escape(f));
                }
                s.push_str("</tr>");
            }
            s.push_str("</table>\n");
        }
        Block::Renders(grid) => {
            s.push_str("<table class=\"renders\"><tr><th>view</th>");
            for c in &grid.columns {
                let _ = write!(s, "<th>{}</th>", escape(c));
            }
            s.push_str("</tr>\n");
            for row in &grid.rows {
                let _ = write!(s, "<tr><td>{}</td>", escape(&row.view));
                for (cell, column) in row.cells.iter().zip(&grid.columns) {
                    match cell {
                        Some(file) => {
                            let _ = write!(
                                s,
                                "<td><img src=\"{}\" alt=\"{} {}\"></td>",
                                escape(file),
                                escape(column),
                                escape(&row.view)
                            );
                        }
                        None => s.push_str("<td>no render</td>"),
                    }
                }
                s.push_str("</tr>\n");
            }
            s.push_str("</table>\n");
        }
    }
}

/// The whole page.
pub fn page(info: &RunInfo, sections: &[Section]) -> String {
    let mut s = String::new();
    let title = info
        .dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| info.dir.display().to_string());
    let _ = write!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta http-equiv=\"Content-Security-Policy\" content=\"script-src 'none'; object-src 'none'; base-uri 'none'; form-action 'none'\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>omnisplat run report: {}</title><style>{STYLE}</style></head>\n<body>\n",
        escape(&title)
    );
    let _ = writeln!(s, "<h1>Run report: {}</h1>", escape(&title));
    let _ = write!(
        s,
        "<p>Run folder <code>{}</code>",
        escape(&info.dir.display().to_string())
    );
    if let Some(d) = &info.device {
        let _ = write!(s, " · device {}", escape(d));
    }
    if let Some(t) = info.seconds {
        let _ = write!(s, " · {t:.1} s in all");
    }
    s.push_str("</p>\n");
    if let Some(note) = &info.run_json_note {
        let _ = writeln!(s, "<p class=\"problem\">{}</p>", escape(note));
    }
    let problems = info.problems();
    if !problems.is_empty() {
        s.push_str("<div class=\"problems\" id=\"problems\"><b>Stages not shown in full:</b><ul>");
        for p in &problems {
            let _ = write!(s, "<li>{}</li>", escape(p));
        }
        s.push_str("</ul></div>\n");
    }
    s.push_str("<nav><a href=\"#stage-table\">stages</a>");
    for sec in sections {
        let _ = write!(s, " · <a href=\"#{}\">{}</a>", sec.id, escape(&sec.title));
    }
    s.push_str("</nav>\n");

    s.push_str("<h2 id=\"stage-table\">Stages</h2>\n");
    stage_table(&mut s, info);
    s.push_str("<h3>Gate decisions</h3>\n");
    decisions(&mut s, info);
    s.push_str("<h3>Warnings</h3>\n");
    warnings(&mut s, info);
    s.push_str("<h3>Counts</h3>\n");
    counts(&mut s, info);

    for sec in sections {
        let _ = writeln!(s, "<h2 id=\"{}\">{}</h2>", sec.id, escape(&sec.title));
        for b in &sec.blocks {
            block(&mut s, b);
        }
    }
    s.push_str("</body></html>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markup_and_quotes_are_escaped() {
        assert_eq!(
            escape("<script>alert('x' & \"y\")</script>"),
            "&lt;script&gt;alert(&#39;x&#39; &amp; &quot;y&quot;)&lt;/script&gt;"
        );
        assert_eq!(escape("plain frame_0001.png"), "plain frame_0001.png");
    }
}
