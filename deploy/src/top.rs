//! `opr top`: a live terminal dashboard of one run — its processes by host and role, the learning
//! curve so far, the replay server's tables — refreshed in the background, so a slow or absent
//! replay server never freezes the screen, and the run itself never waits on it (the dashboard
//! only asks the replay server for stats and reads the run folder's metrics.csv).

use anyhow::{Context, Result};
use clap::Args;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Cell, Chart, Dataset, GraphType, Paragraph, Row, Table, Wrap};
use ratatui::Frame;
use serde_json::Value;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct TopArgs {
    /// Run id (default: the newest run under --runs-dir).
    #[arg(long)]
    run_id: Option<String>,
    /// Folder of run folders, to find the run.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// The run folder itself (instead of --runs-dir/--run-id); its run id is read from its
    /// config.toml.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Seconds between refreshes.
    #[arg(long, default_value_t = 1.0)]
    interval: f64,
    /// Print one frame as text (`--width` × `--height` characters) and exit: for logs and scripts.
    #[arg(long)]
    once: bool,
    #[arg(long, default_value_t = 120)]
    width: u16,
    #[arg(long, default_value_t = 40)]
    height: u16,
}

/// Which pane fills the screen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum View {
    #[default]
    All,
    Processes,
    Curve,
    Replay,
}

impl View {
    fn next(self) -> Self {
        match self {
            Self::All => Self::Processes,
            Self::Processes => Self::Curve,
            Self::Curve => Self::Replay,
            Self::Replay => Self::All,
        }
    }
}

/// What one refresh saw.
#[derive(Clone, Debug)]
pub struct Snapshot {
    pub run_id: String,
    /// `opr stats --json`'s object, or why there is none (no live run).
    pub stats: std::result::Result<Value, String>,
    /// (env steps, mean return, success, stage, target) of metrics.csv's rows so far.
    pub curve: Vec<[f64; 5]>,
    /// Restarts by process name (`actor-0`, `learner`, …) of the run folder's host, from the
    /// supervisor's `restarts.json`.
    pub restarts: std::collections::BTreeMap<String, u64>,
    /// World, algorithm and the hosts' names, from the run's config.
    pub world: String,
    pub algorithm: String,
    pub hosts: Vec<String>,
}

impl Default for Snapshot {
    fn default() -> Self {
        Self { run_id: String::new(), stats: Err("not asked yet".into()), curve: Vec::new(), restarts: Default::default(), world: String::new(), algorithm: String::new(), hosts: Vec::new() }
    }
}

impl Snapshot {
    /// Reads the run folder and asks the replay server (at most `timeout`).
    pub fn take(run_id: &str, run_dir: &std::path::Path, timeout: Duration) -> Self {
        let stats = crate::stats::query(run_id, timeout).map_err(|e| format!("{e:#}"));
        let curve = crate::plot::read_columns(&run_dir.join("metrics.csv"), &["env_steps", "mean_return", "success", "stage", "target", "episodes"])
            .map(|rows| rows.into_iter().filter(|r| r[5] > 0.0).map(|r| [r[0], r[1], r[2], r[3], r[4]]).collect())
            .unwrap_or_default();
        let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[]).ok();
        let restarts = std::fs::read_to_string(run_dir.join("restarts.json")).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default();
        Self {
            run_id: run_id.to_string(),
            stats,
            curve,
            restarts,
            world: cfg.as_ref().map(|c| c.run.world.to_string()).unwrap_or_default(),
            algorithm: cfg.as_ref().map(|c| c.learner.algorithm.name().to_string()).unwrap_or_default(),
            hosts: cfg.map(|c| c.cluster.hosts.iter().map(|h| h.name.clone()).collect()).unwrap_or_default(),
        }
    }

    fn host_name(&self, h: u64) -> String {
        self.hosts.get(h as usize).cloned().unwrap_or_else(|| if h == 0 { "main".into() } else { format!("host{h}") })
    }
}

pub fn run(args: TopArgs) -> Result<()> {
    let (run_id, run_dir) = match (&args.run_dir, &args.run_id) {
        (Some(dir), Some(id)) => (id.clone(), dir.clone()),
        // The id the run was started with (a folder named by `opr up --run-dir` need not be it).
        (Some(dir), None) => match crate::config::RunConfig::load(Some(&dir.join("config.toml")), &[]).map(|c| c.run.id) {
            Ok(id) if !id.is_empty() => (id, dir.clone()),
            _ => (dir.file_name().context("--run-dir names no folder")?.to_string_lossy().to_string(), dir.clone()),
        },
        (None, Some(id)) => (id.clone(), args.runs_dir.join(id)),
        (None, None) => {
            let id = crate::stats::newest_run(&args.runs_dir)?;
            (id.clone(), args.runs_dir.join(id))
        }
    };
    let timeout = Duration::from_secs_f64(args.interval.clamp(0.2, 5.0));
    if args.once {
        let snap = Snapshot::take(&run_id, &run_dir, timeout);
        print!("{}", render_text(&snap, View::All, args.width, args.height)?);
        return Ok(());
    }
    // Refreshes in a thread of their own: the screen answers keys while a query waits.
    let (tx, rx) = mpsc::channel();
    let interval = Duration::from_secs_f64(args.interval.max(0.1));
    let (id, dir) = (run_id.clone(), run_dir.clone());
    std::thread::spawn(move || loop {
        let t0 = Instant::now();
        if tx.send(Snapshot::take(&id, &dir, timeout)).is_err() {
            break;
        }
        std::thread::sleep(interval.saturating_sub(t0.elapsed()));
    });
    let mut terminal = ratatui::init();
    let result = (|| -> Result<()> {
        let mut snap = Snapshot { run_id: run_id.clone(), stats: Err("waiting for the first answer…".into()), ..Default::default() };
        let mut view = View::All;
        loop {
            while let Ok(s) = rx.try_recv() {
                snap = s;
            }
            terminal.draw(|f| draw(f, &snap, view))?;
            if event::poll(Duration::from_millis(100))? {
                if let Event::Key(k) = event::read()? {
                    if k.kind != KeyEventKind::Press {
                        continue;
                    }
                    match k.code {
                        KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                        KeyCode::Tab => view = view.next(),
                        KeyCode::Char('1') => view = View::Processes,
                        KeyCode::Char('2') => view = View::Curve,
                        KeyCode::Char('3') => view = View::Replay,
                        KeyCode::Char('0') | KeyCode::Char('a') => view = View::All,
                        _ => {}
                    }
                }
            }
        }
    })();
    ratatui::restore();
    result
}

/// One frame drawn into a buffer of `width` × `height` and returned as lines of text.
pub fn render_text(snap: &Snapshot, view: View, width: u16, height: u16) -> Result<String> {
    let mut terminal = ratatui::Terminal::new(ratatui::backend::TestBackend::new(width, height))?;
    terminal.draw(|f| draw(f, snap, view))?;
    let buf = terminal.backend().buffer();
    let mut out = String::new();
    for y in 0..buf.area.height {
        let line: String = (0..buf.area.width).map(|x| buf[(x, y)].symbol()).collect();
        out += line.trim_end();
        out.push('\n');
    }
    Ok(out)
}

pub fn draw(f: &mut Frame, snap: &Snapshot, view: View) {
    let [header, body, keys] = Layout::vertical([Constraint::Length(1), Constraint::Min(5), Constraint::Length(1)]).areas(f.area());
    f.render_widget(Paragraph::new(header_line(snap)), header);
    f.render_widget(Paragraph::new("keys: 1 processes · 2 learning curve · 3 replay · 0 all · tab next · q quit").style(Style::default().fg(Color::DarkGray)), keys);
    let stats = match &snap.stats {
        Ok(v) => v,
        Err(why) => {
            let text = format!("No live run {:?}: {why}\n\nStart one with `opr up`; this screen keeps asking every refresh.", snap.run_id);
            f.render_widget(Paragraph::new(text).wrap(Wrap { trim: true }).block(Block::default().borders(Borders::ALL).title(" not live ")), body);
            return;
        }
    };
    match view {
        View::Processes => processes(f, body, snap, stats),
        View::Curve => curve(f, body, snap),
        View::Replay => replay(f, body, stats),
        View::All => {
            // The processes' table as tall as its rows (a border, a header), at most 45 %.
            let rows = stats["processes"].as_array().map_or(0, Vec::len) as u16;
            let tall = (rows + 3).min(body.height * 45 / 100).max(4);
            let [top, bottom] = Layout::vertical([Constraint::Length(tall), Constraint::Min(5)]).areas(body);
            let [left, right] = Layout::horizontal([Constraint::Percentage(55), Constraint::Percentage(45)]).areas(bottom);
            processes(f, top, snap, stats);
            curve(f, left, snap);
            replay(f, right, stats);
        }
    }
}

fn header_line(snap: &Snapshot) -> Line<'static> {
    let mut spans = vec![Span::styled(format!("opr top — run {}", snap.run_id), Style::default().add_modifier(Modifier::BOLD))];
    if !snap.world.is_empty() {
        spans.push(Span::raw(format!("   {} · {}", snap.world, snap.algorithm)));
    }
    if let Some(last) = snap.curve.last() {
        spans.push(Span::raw(format!("   {:.2} M env steps · stage {} (target {})", last[0] / 1e6, last[3], last[4])));
    }
    if let Ok(v) = &snap.stats {
        spans.push(Span::raw(format!("   replay up {:.0} s", v["uptime_s"].as_f64().unwrap_or(0.0))));
    }
    Line::from(spans)
}

fn processes(f: &mut Frame, area: Rect, snap: &Snapshot, v: &Value) {
    let num = |x: &Value| x.as_f64().unwrap_or(0.0);
    let header = Row::new(["host", "process", "pid", "env steps", "frames/s", "policy lag", "RSS MiB", "rejected", "restarts", "heard"]).style(Style::default().add_modifier(Modifier::BOLD));
    let rows: Vec<Row> = v["processes"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|p| {
            let role = p["role"].as_str().unwrap_or("?");
            let name = if role == "actor" { format!("actor-{}", p["index"]) } else { role.to_string() };
            let rejected: u64 = p["rejected"].as_object().into_iter().flatten().map(|(_, n)| n.as_u64().unwrap_or(0)).sum();
            let age = num(&p["heartbeat_age_s"]);
            let style = if age > 5.0 { Style::default().fg(Color::Red) } else { Style::default() };
            // Each process's status carries its supervisor's count (any host's); the run folder's
            // `restarts.json` has this host's before the restarted process is heard.
            let local = snap.restarts.get(&name).filter(|_| p["host"].as_u64() == Some(0)).copied();
            let restarts = p["restarts"].as_u64().max(local).map_or_else(|| "–".to_string(), |n| n.to_string());
            Row::new([
                snap.host_name(p["host"].as_u64().unwrap_or(0)),
                name,
                p["pid"].to_string(),
                format!("{}", p["env_steps"].as_u64().unwrap_or(0)),
                format!("{:.0}", num(&p["frames_per_s"])),
                if role == "learner" { format!("{:.2}", num(&p["policy_lag"])) } else { String::new() },
                format!("{:.1}", num(&p["rss_mb"])),
                rejected.to_string(),
                restarts,
                format!("{age:.1} s ago"),
            ])
            .style(style)
        })
        .collect();
    let hosts: Vec<String> = v["hosts"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|h| {
            let name = snap.host_name(h["host"].as_u64().unwrap_or(0));
            let state = if h["present"] == true { "present" } else { "gone" };
            match (h["joins"].as_u64(), h["leaves"].as_u64()) {
                (Some(j), Some(l)) => format!("{name} {state} (joined {j}, left {l})"),
                _ => format!("{name} {state}"),
            }
        })
        .collect();
    let widths = [6, 10, 8, 12, 10, 10, 8, 8, 8, 10].map(Constraint::Length);
    let title = format!(" processes (1) · hosts: {} ", hosts.join(", "));
    f.render_widget(Table::new(rows, widths).header(header).block(Block::default().borders(Borders::ALL).title(title)), area);
}

fn curve(f: &mut Frame, area: Rect, snap: &Snapshot) {
    let block = Block::default().borders(Borders::ALL).title(" learning curve (2): success drawn from 0 to the top of the return axis ");
    if snap.curve.is_empty() {
        f.render_widget(Paragraph::new("no finished episode yet (metrics.csv)").block(block), area);
        return;
    }
    let returns: Vec<(f64, f64)> = snap.curve.iter().map(|r| (r[0] / 1e6, r[1])).collect();
    let (lo, hi) = returns.iter().fold((0.0f64, f64::MIN), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
    let hi = if hi > lo { hi } else { lo + 1.0 };
    // Success (0..1) drawn on the return axis, scaled to its top.
    let success: Vec<(f64, f64)> = snap.curve.iter().map(|r| (r[0] / 1e6, lo + r[2] * (hi - lo))).collect();
    let x_max = returns.last().map_or(1.0, |p| p.0).max(1e-6);
    let datasets = vec![
        Dataset::default().name("mean return").marker(symbols::Marker::Braille).graph_type(GraphType::Line).style(Style::default().fg(Color::Cyan)).data(&returns),
        Dataset::default().name("success").marker(symbols::Marker::Braille).graph_type(GraphType::Line).style(Style::default().fg(Color::Green)).data(&success),
    ];
    let chart = Chart::new(datasets)
        .block(block)
        .x_axis(Axis::default().title("env steps (M)").bounds([0.0, x_max]).labels([Line::from("0"), Line::from(format!("{:.2}", x_max / 2.0)), Line::from(format!("{x_max:.2}"))]))
        .y_axis(Axis::default().title("return").bounds([lo, hi]).labels([Line::from(format!("{lo:.1}")), Line::from(format!("{hi:.1}"))]));
    f.render_widget(chart, area);
}

fn replay(f: &mut Frame, area: Rect, v: &Value) {
    let num = |x: &Value| x.as_f64().unwrap_or(0.0);
    let header = Row::new(["target", "stored / quota", "", "mean ret", "success", "evicted"]).style(Style::default().add_modifier(Modifier::BOLD));
    let rows: Vec<Row> = v["targets"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|t| {
            let (stored, quota) = (t["stored"].as_u64().unwrap_or(0), t["quota"].as_u64().unwrap_or(0));
            let filled = if quota > 0 { (stored as f64 / quota as f64).clamp(0.0, 1.0) } else { 0.0 };
            let bar: String = (0..10).map(|i| if (i as f64) < filled * 10.0 { '█' } else { '·' }).collect();
            Row::new([
                Cell::from(t["target"].to_string()),
                Cell::from(format!("{stored} / {quota}")),
                Cell::from(bar).style(Style::default().fg(Color::Green)),
                Cell::from(format!("{:.2}", num(&t["mean_return"]))),
                Cell::from(format!("{:.0} %", 100.0 * num(&t["success_share"]))),
                Cell::from(t["evictions"].to_string()),
            ])
        })
        .collect();
    let title = format!(" replay (3): {} retention ", v["retention"].as_str().unwrap_or("?"));
    let [table_area, extra] = Layout::vertical([Constraint::Min(3), Constraint::Length(3)]).areas(area);
    let widths = [6, 16, 10, 9, 8, 8].map(Constraint::Length);
    f.render_widget(Table::new(rows, widths).header(header).block(Block::default().borders(Borders::ALL).title(title)), table_area);
    let mut lines = vec![format!(
        "{} episodes, {:.1} MiB · inserts {:.1}/s · samples {:.1}/s",
        v["stored_total"].as_u64().unwrap_or(0),
        num(&v["bytes_total"]) / 1048576.0,
        num(&v["insert_rate"]),
        num(&v["sample_rate"])
    )];
    let mut more = format!("rejected messages: {}", v["rejected_total"].as_u64().unwrap_or(0));
    if v["transitions_capacity"].as_u64().unwrap_or(0) > 0 {
        more += &format!(" · transitions (DQN): {} of {} kept", v["transitions_stored"], v["transitions_capacity"]);
    }
    lines.push(more);
    f.render_widget(Paragraph::new(lines.join("\n")).wrap(Wrap { trim: true }), extra);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_live_run_it_says_so() {
        let snap = Snapshot { run_id: "gone".into(), stats: Err("no replay server answered".into()), ..Default::default() };
        let text = render_text(&snap, View::All, 100, 20).unwrap();
        assert!(text.contains("No live run \"gone\"") && text.contains("no replay server answered"), "{text}");
    }

    #[test]
    fn it_shows_processes_tables_and_the_curve() {
        let stats = serde_json::json!({
            "uptime_s": 12.0, "retention": "optimal", "stored_total": 40, "bytes_total": 2097152.0, "insert_rate": 3.5, "sample_rate": 1.0,
            "rejected_total": 0, "transitions_capacity": 0,
            "targets": [{"target": 0, "stored": 40, "quota": 80, "mean_return": 9.5, "success_share": 1.0, "evictions": 2}],
            "processes": [
                {"role": "learner", "index": 0, "pid": 42, "host": 0, "env_steps": 123456, "frames_per_s": 99000.0, "policy_lag": 0.9, "rss_mb": 50.0, "rejected": {}, "heartbeat_age_s": 0.4},
                {"role": "actor", "index": 1, "pid": 43, "host": 1, "env_steps": 60000, "frames_per_s": 50000.0, "policy_lag": 0.0, "rss_mb": 20.0, "rejected": {"bad_magic": 2}, "heartbeat_age_s": 0.2}
            ],
            "hosts": [{"host": 0, "present": true, "joins": 1, "leaves": 0}, {"host": 1, "present": true, "joins": 2, "leaves": 1}]
        });
        let restarts = [("learner".to_string(), 3u64), ("actor-1".to_string(), 9)].into();
        let snap = Snapshot { run_id: "r".into(), stats: Ok(stats), curve: vec![[20000.0, 5.0, 0.1, 0.0, 0.0], [40000.0, 9.0, 0.5, 0.0, 0.0]], restarts, world: "cartpole".into(), algorithm: "a2c".into(), hosts: vec!["a".into(), "b".into()] };
        let text = render_text(&snap, View::All, 140, 40).unwrap();
        for want in ["run r", "cartpole · a2c", "actor-1", "learner", "123456", "b present (joined 2, left 1)", "40 / 80", "█████·····", "inserts 3.5/s", "learning curve", "0.04 M env steps"] {
            assert!(text.contains(want), "{want:?} missing:\n{text}");
        }
        let tokens = |who: &str| text.lines().find(|l| l.contains(who)).unwrap().split_whitespace().map(str::to_string).collect::<Vec<_>>();
        assert_eq!(tokens("learner")[8], "3", "the learner's restarts: {:?}", tokens("learner"));
        assert_eq!(tokens("actor-1")[7], "–", "actor-1 runs on host b, whose supervisor this folder does not hear: {:?}", tokens("actor-1"));
        let replay_only = render_text(&snap, View::Replay, 140, 40).unwrap();
        assert!(replay_only.contains("40 / 80") && !replay_only.contains("actor-1"), "{replay_only}");
    }
}
