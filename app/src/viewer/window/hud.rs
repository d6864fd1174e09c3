//! The HUD: a panel in the top-right corner that can be collapsed (Tab, or its button). The
//! volume is framed in the space left of it, and the frames requested follow that space.

/// What the HUD shows, gathered before the egui pass.
pub struct HudState {
    pub fps: f64,
    pub server_fps: f64,
    pub age_ms: f64,
    pub latency_ms: f64,
    pub holes: f64,
    pub method: &'static str,
    pub level: &'static str,
    pub on: &'static str,
    pub heuristic: String,
    pub tf: String,
    pub stereo: Option<&'static str>,
    pub refused: u64,
    /// A time-varying volume: the step shown and the steps per second (0: paused).
    pub time: Option<(u32, f64)>,
}

/// Width of the open panel, in points.
pub const PANEL_WIDTH: f32 = 230.0;

/// The strip the open HUD takes at the right edge, in points (the panel and its margins).
pub const STRIP: f32 = PANEL_WIDTH + 24.0;

/// Draws the HUD; returns whether it was toggled.
pub fn show(ctx: &egui::Context, open: bool, s: &HudState) -> bool {
    let mut toggle = false;
    if open {
        let win = egui::Window::new("voxwarp")
            .anchor(egui::Align2::RIGHT_TOP, [-8.0, 8.0])
            .fixed_size([PANEL_WIDTH, 0.0])
            .title_bar(false)
            .resizable(false);
        win.show(ctx, |ui| {
            ui.horizontal(|ui| {
                ui.strong("voxwarp");
                toggle |= ui.small_button("hide ▸").clicked();
            });
            ui.separator();
            ui.label(format!("display {:.0} fps", s.fps));
            ui.label(format!("server {:.1} fps", s.server_fps));
            ui.label(format!("frame age {:.0} ms", s.age_ms));
            ui.label(format!("link {:.0} ms round trip", s.latency_ms));
            let holes = if s.holes.is_nan() { "-".to_string() } else { format!("{:.1} %", s.holes * 100.0) };
            ui.label(format!("holes {holes}"));
            ui.label(format!("{} on the {} ({})", s.method, s.on, s.level));
            ui.label(format!("heuristic {}", s.heuristic));
            ui.label(format!("tf {}", s.tf));
            if let Some(out) = s.stereo {
                ui.label(format!("stereo {out}"));
            }
            if let Some((step, fps)) = s.time {
                let how = if fps > 0.0 { format!("playing {fps:.0}/s") } else { "paused".into() };
                ui.label(format!("time step {step} ({how})"));
            }
            if s.refused > 0 {
                ui.colored_label(egui::Color32::YELLOW, format!("{} pairs refused", s.refused));
            }
            ui.separator();
            ui.small("drag: orbit · right drag: pan · wheel: zoom");
            ui.small("H heuristic · M method · T tf · L latency · R reprojection · Tab HUD");
            if s.time.is_some() {
                ui.small("Space play/pause · , . step back/on");
            }
        });
    } else {
        egui::Area::new(egui::Id::unique("hud-button")).anchor(egui::Align2::RIGHT_TOP, [-8.0, 8.0]).show(ctx, |ui| {
            toggle |= ui.small_button("◂ voxwarp").clicked();
        });
    }
    toggle
}
