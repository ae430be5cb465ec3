//! The demo's `report.html`: its figures from the follower's recording, drawn by
//! [`follower_analysis::report`] into one self-contained page. The tool tip's path
//! commanded, corrected and followed on two planes over the scan (the source method's
//! Fig. 6), the clearance the follower measured with `d_safe` and `d_safe - epsilon`,
//! the active constraints and the QP's time, how the commands arrived (the time since
//! the newest one arrived, each cycle: what the watchdog judges), and the WAN's delay and loss
//! second by second as the link emulator applied them, each way. Loss comes from the
//! emulator, not from gaps in the commands' numbers: the follower records the command
//! its loop took, the newest of each cycle's arrivals, so a gap there is not a loss.

use std::path::{Path, PathBuf};

use follower_analysis::report::{colors, time_series_svg, tip_paths_svg, HtmlReport, Reference, Series, TipPath};
use follower_core::cycle::{quaternion, Registration};
use follower_core::follower::to_pose;
use follower_site::recording::Recording;
use guidance::Tool;
use link_emulator::schedule::SecondReport;
use proto::messages::Mode;

use crate::report::DemoReport;

/// What the figures are drawn from.
pub struct DemoFigures<'a> {
    pub recorded: &'a Recording,
    pub volume: &'a neural_field::SdfVolume,
    pub registration: &'a Registration,
    pub tool: &'a Tool,
    /// Where the planes cross (patient frame, metres): the route's deepest point.
    pub planes_at: [f64; 3],
    pub report: &'a DemoReport,
    /// The follower's watchdog, milliseconds.
    pub stale_timeout_ms: f64,
}

/// The tool tip (its last sample) in the patient frame for a flange pose in `base`.
fn tip(tool: &Tool, registration: &Registration, flange: &follower_core::kinematics::Pose) -> [f64; 3] {
    let pose = registration.to_patient(flange);
    let mut points = vec![[0.0; 3]; tool.samples.len()];
    tool.place(pose.translation.into(), quaternion(&pose.rotation), &mut points);
    points.last().copied().unwrap_or(pose.translation.into())
}

/// Writes `out/report.html`; its path.
pub fn write_report_html(out: &Path, f: &DemoFigures<'_>) -> anyhow::Result<PathBuf> {
    let cycles = &f.recorded.cycles;
    let t0 = cycles.first().map_or(0, |c| c.now_ns);
    let seconds = |ns: u64| ns.saturating_sub(t0) as f64 * 1e-9;
    let (mut commanded, mut corrected, mut actual) = (Vec::new(), Vec::new(), Vec::new());
    for c in cycles {
        actual.push(tip(f.tool, f.registration, &follower_core::kinematics::forward(&c.joints)));
        if let Some(p) = &c.commanded {
            commanded.push(tip(f.tool, f.registration, &to_pose(p)));
        }
        if let Some(p) = &c.corrected {
            corrected.push(tip(f.tool, f.registration, &to_pose(p)));
        }
    }
    let paths = tip_paths_svg(
        "Tool tip: commanded, corrected by guidance, followed",
        f.volume,
        f.planes_at,
        &[
            TipPath { label: "commanded (leader)", color: colors::COMMANDED, points: &commanded },
            TipPath { label: "corrected (guidance)", color: colors::CORRECTED, points: &corrected },
            TipPath { label: "followed (arm)", color: colors::ACTUAL, points: &actual },
        ],
    )?;
    let r = f.report;
    let mm = 1e3;
    let clearance = Series {
        label: "least clearance of the tool, by the field".into(),
        color: colors::INF,
        points: cycles.iter().filter_map(|c| Some((seconds(c.now_ns), c.min_clearance_m? * mm))).collect(),
        markers: false,
    };
    let clearance_svg = time_series_svg(
        "Clearance over time",
        "time (s)",
        "clearance (mm)",
        &[clearance],
        &[
            Reference { label: "d_safe".into(), y: r.d_safe_m * mm, color: colors::D_SAFE },
            Reference { label: "d_safe - epsilon".into(), y: (r.d_safe_m - r.epsilon_m) * mm, color: colors::EPSILON },
            Reference { label: "least, by the scan (audit)".into(), y: r.min_clearance_m * mm, color: colors::NONE },
        ],
    )?;
    let active = Series {
        label: "active constraints".into(),
        color: colors::CORRECTED,
        points: cycles
            .iter()
            .map(|c| {
                let n = match c.mode {
                    Mode::Guided { active_constraints } => active_constraints as f64,
                    _ => 0.0,
                };
                (seconds(c.now_ns), n)
            })
            .collect(),
        markers: false,
    };
    let active_svg = time_series_svg("Active constraints", "time (s)", "constraints", &[active], &[])?;
    let qp = Series {
        label: "QP solve".into(),
        color: colors::COMMANDED,
        points: cycles.iter().filter(|c| c.qp_s > 0.0).map(|c| (seconds(c.now_ns), c.qp_s * 1e6)).collect(),
        markers: false,
    };
    let cycle = Series {
        label: "whole cycle".into(),
        color: colors::D_SAFE,
        points: cycles.iter().map(|c| (seconds(c.now_ns), c.total_s * 1e6)).collect(),
        markers: false,
    };
    let timing_svg = time_series_svg("Compute time per cycle", "time (s)", "time (us)", &[cycle, qp], &[])?;
    let age = Series {
        label: "since the newest command arrived".into(),
        color: colors::COMMANDED,
        points: cycles.iter().filter_map(|c| Some((seconds(c.now_ns), c.command_age_ns? as f64 * 1e-6))).collect(),
        markers: false,
    };
    let age_svg = time_series_svg(
        "Commands at the follower: time since the newest arrived",
        "time (s)",
        "since arrival (ms)",
        &[age],
        &[Reference { label: "watchdog".into(), y: f.stale_timeout_ms, color: colors::NONE }],
    )?;
    let (wan_delay_svg, wan_loss_svg) = wan_svgs(f.report)?;
    let page = HtmlReport {
        title: format!("Telefield demo: {} with field {}", r.scan, r.field),
        summary: format!(
            "Three sites across an emulated WAN ({:.0} ms delay, {:.0} % loss): the scripted operator drives the \
             follower, whose guidance keeps the tool's surface d_safe = {:.1} mm from the field's wall. Verdict: {}.",
            r.wan.delay_ms,
            r.wan.loss * 100.0,
            r.d_safe_m * mm,
            r.verdict_text()
        ),
        numbers: vec![
            ("verdict".into(), r.verdict_text()),
            ("least clearance (scan's exact distance)".into(), format!("{:.2} mm", r.min_clearance_m * mm)),
            ("d_safe - epsilon".into(), format!("{:.2} mm", (r.d_safe_m - r.epsilon_m) * mm)),
            ("epsilon".into(), format!("{:.2} mm ({})", r.epsilon_m * mm, r.epsilon_source)),
            ("reach".into(), format!("{:.1} mm", r.reach_m * mm)),
            ("engagements, stale holds".into(), format!("{}, {}", r.engagements, r.stale_holds)),
            ("cycles, overruns".into(), format!("{}, {}", r.cycles, r.cycle_overruns)),
        ],
        figures: vec![
            (
                paths,
                "The tool tip's path on the sagittal and coronal planes through the route's deepest point, over the \
                 scan's slices (air dark, tissue grey): what the leader commanded, what guidance corrected it to, and \
                 where the arm went (drawn last, so the corrected path shows only where the arm did not \
                 reach it)."
                    .into(),
            ),
            (
                clearance_svg,
                "The least clearance of the whole tool as the follower's field measured it each cycle, against d_safe, \
                 d_safe - epsilon (epsilon: the field's certified error) and the least clearance the audit found \
                 against the scan's exact distance."
                    .into(),
            ),
            (active_svg, "Constraints active in the guidance's QP each cycle.".into()),
            (timing_svg, "Compute time of each control cycle and of its QP solve.".into()),
            (
                age_svg,
                "How long before each cycle the newest command had arrived at the follower (the leader's period, \
                 and the gaps the WAN's jitter and loss leave), against the watchdog's stale timeout, which judges \
                 this same age (the sites' clocks differ, so arrival, not sending, is what the follower can time)."
                    .into(),
            ),
            (
                wan_delay_svg,
                "The delay the emulated WAN applied, second by second (packets by the second they entered the \
                 link): mean and largest, towards the follower (commands, engage requests) and back (state, \
                 haptic feedback), against the configured one-way delay."
                    .into(),
            ),
            (
                wan_loss_svg,
                "The share of packets the emulated WAN lost each second, each way, against the configured loss."
                    .into(),
            ),
        ],
    };
    let path = out.join("report.html");
    std::fs::write(&path, page.html())?;
    Ok(path)
}

/// The WAN's delay and loss per second, both ways, from the link emulator's timelines.
fn wan_svgs(r: &DemoReport) -> anyhow::Result<(String, String)> {
    // Seconds with traffic for loss, seconds with deliveries for delay (a second wholly
    // inside a partition has no delay to show).
    let points = |timeline: &[SecondReport], keep: fn(&SecondReport) -> bool, value: fn(&SecondReport) -> f64| {
        timeline.iter().enumerate().filter(|(_, s)| keep(s)).map(|(i, s)| (i as f64 + 0.5, value(s))).collect()
    };
    let (forward, backward) = (&r.wan_forward.timeline, &r.wan_backward.timeline);
    let sent = |s: &SecondReport| s.packets > 0;
    let delivered = |s: &SecondReport| s.delivered > 0;
    let delay = |timeline, value| points(timeline, delivered, value);
    let loss = |timeline| points(timeline, sent, |s| s.loss_share() * 100.0);
    let series = |label: &str, color, points| Series { label: label.into(), color, points, markers: false };
    let delay_svg = time_series_svg(
        "The WAN: delay applied, second by second",
        "time since the link came up (s)",
        "one-way delay (ms)",
        &[
            series("towards the follower, mean", colors::COMMANDED, delay(forward, SecondReport::delay_mean_ms)),
            series("towards the follower, largest", colors::CORRECTED, delay(forward, |s| s.delay_max_ms)),
            series("back to the surgeon, mean", colors::ACTUAL, delay(backward, SecondReport::delay_mean_ms)),
        ],
        &[Reference { label: "configured".into(), y: r.wan.delay_ms, color: colors::D_SAFE }],
    )?;
    let loss_svg = time_series_svg(
        "The WAN: packets lost, second by second",
        "time since the link came up (s)",
        "lost (%)",
        &[
            series("towards the follower", colors::COMMANDED, loss(forward)),
            series("back to the surgeon", colors::ACTUAL, loss(backward)),
        ],
        &[Reference { label: "configured".into(), y: r.wan.loss * 100.0, color: colors::D_SAFE }],
    )?;
    Ok((delay_svg, loss_svg))
}
