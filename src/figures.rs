//! Figures as PNG files, drawn with `plotters` into an RGB bitmap, their text in DejaVu Sans
//! compiled into the binary (these machines have no system fonts).
//!
//! - [`MazeFigure`]: a Maze2D map with trajectories and subgoal sequences (the HDMI paper's Fig. 8),
//!   with a title, the cells' row and column indices and a legend;
//! - [`PALETTE`]: the fixed colours that layers pick by index;
//! - `render_png`: the one place that opens a bitmap, runs a drawing and writes the file, for every
//!   figure kind;
//! - [`CurveFigure`]: learning curves on a log axis, with a title, labelled axes and a legend.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, anyhow, bail};
use hdmi_sim::maps::Grid;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Layer colours, picked by index modulo the length: the "tab10" set without its grey, which
/// would read as a wall.
pub const PALETTE: [RGBColor; 9] = [
    RGBColor(31, 119, 180),  // blue
    RGBColor(255, 127, 14),  // orange
    RGBColor(44, 160, 44),   // green
    RGBColor(214, 39, 40),   // red
    RGBColor(148, 103, 189), // purple
    RGBColor(140, 86, 75),   // brown
    RGBColor(227, 119, 194), // pink
    RGBColor(188, 189, 34),  // olive
    RGBColor(23, 190, 207),  // cyan
];

/// The colour of wall cells.
pub const WALL: RGBColor = RGBColor(64, 64, 64);

/// The colour of free cells.
pub const FREE: RGBColor = WHITE;

/// Pixels per maze cell, on both axes.
pub const CELL_PX: u32 = 80;

/// The palette colour of layer index `colour` (wrapping around).
pub fn palette(colour: usize) -> RGBColor {
    PALETTE[colour % PALETTE.len()]
}

/// A drawing's result in the bitmap backend.
type DrawResult =
    Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

/// Opens a `width` × `height` bitmap on `path` (a `.png`; its parent folders are created), runs
/// `draw` on it in pixel coordinates (origin top left) and writes the file.
fn render_png(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult,
) -> anyhow::Result<()> {
    // The encoder picks the format from the extension; only PNG is promised.
    let is_png = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        bail!("figure path {} must end in .png", path.display());
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating the folder {} for a figure", parent.display()))?;
    }
    register_font()?;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    draw(&root)
        .and_then(|()| root.present())
        .with_context(|| format!("writing the figure {}", path.display()))
}

/// The font family every figure's text is set in.
const FONT: &str = "sans-serif";

/// Registers DejaVu Sans as [`FONT`] (once per process).
fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
                .map_err(|_| "the compiled-in DejaVu Sans font does not parse".to_owned())
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// Text of `size` pixels anchored at its `h`orizontal and `v`ertical position.
fn text_style(size: u32, h: HPos, v: VPos) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font()).color(&BLACK).pos(Pos::new(h, v))
}

/// A polyline in maze units with its palette index.
#[derive(Clone, Debug)]
struct Layer {
    xy: Vec<[f32; 2]>,
    colour: usize,
}

/// Pixels left of the maze (the row indices).
const MAZE_LEFT: u32 = 48;
/// Pixels above the maze (the title, then the column indices).
const MAZE_TOP: u32 = 64;
/// Pixels below the maze (the legend).
const MAZE_BOTTOM: u32 = 56;

/// A Maze2D map (walls dark grey, floor white, [`CELL_PX`] pixels per cell, row 0 at the top and
/// column 0 at the left, so `x` grows downward and `y` rightward, each row and column labelled
/// with its index) with trajectories and subgoal sequences drawn over it, a title above and a
/// legend below. Trajectories are drawn first and subgoals over them, each kind in the order
/// added.
#[derive(Clone, Debug)]
pub struct MazeFigure {
    grid: Grid,
    title: String,
    /// The legend's names of the thin lines and of the dotted ones.
    labels: [String; 2],
    trajectories: Vec<Layer>,
    subgoals: Vec<Layer>,
}

impl MazeFigure {
    /// An empty figure of the map `grid`, titled `title`, its legend naming the thin lines
    /// `paths` and the dotted ones `plans`.
    pub fn new(grid: &Grid, title: &str, paths: &str, plans: &str) -> Self {
        Self {
            grid: grid.clone(),
            title: title.to_owned(),
            labels: [paths.to_owned(), plans.to_owned()],
            trajectories: Vec::new(),
            subgoals: Vec::new(),
        }
    }

    /// The image size in pixels: the maze, (cols, rows) × [`CELL_PX`], and the margins round it.
    pub fn size(&self) -> (u32, u32) {
        let (w, h) = (self.grid.cols() as u32 * CELL_PX, self.grid.rows() as u32 * CELL_PX);
        // Wide enough for the legend on a small map.
        ((MAZE_LEFT + w + 16).max(640), MAZE_TOP + h + MAZE_BOTTOM)
    }

    /// A trajectory: positions `(x, y)` in maze units, drawn as a thin polyline in `colour` (an
    /// index into [`PALETTE`]).
    pub fn trajectory(&mut self, xy: &[[f32; 2]], colour: usize) -> &mut Self {
        self.trajectories.push(Layer { xy: xy.to_vec(), colour });
        self
    }

    /// A subgoal sequence: filled dots joined by a thicker line in `colour` (an index into
    /// [`PALETTE`]); the first is a filled square, the last a dot inside a ring.
    pub fn subgoals(&mut self, xy: &[[f32; 2]], colour: usize) -> &mut Self {
        self.subgoals.push(Layer { xy: xy.to_vec(), colour });
        self
    }

    /// Writes the figure as a PNG to `path` (which must end in `.png`), creating parent folders.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        render_png(path, self.size(), |area| self.draw(area))
    }

    /// The pixel `(column, row)` of the maze position `(x, y)`: cell `(r, c)` covers
    /// `[r − 0.5, r + 0.5] × [c − 0.5, c + 0.5]`, the maze's top left corner at
    /// ([`MAZE_LEFT`], [`MAZE_TOP`]).
    fn pixel([x, y]: [f32; 2]) -> (i32, i32) {
        let px = CELL_PX as f32;
        let u = MAZE_LEFT as f32 + (y + 0.5) * px;
        let v = MAZE_TOP as f32 + (x + 0.5) * px;
        (u.round() as i32, v.round() as i32)
    }

    fn draw(&self, area: &DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult {
        let px = CELL_PX as i32;
        let (left, top) = (MAZE_LEFT as i32, MAZE_TOP as i32);
        area.fill(&WHITE)?;
        let (width, _) = self.size();
        let title = text_style(20, HPos::Center, VPos::Top);
        area.draw(&Text::new(self.title.clone(), (width as i32 / 2, 6), title))?;
        // Row indices (x) down the left, column indices (y) along the top, in maze units.
        let index = text_style(14, HPos::Center, VPos::Center);
        for r in 0..self.grid.rows() as i32 {
            let at = (left / 2 + 6, top + r * px + px / 2);
            area.draw(&Text::new(r.to_string(), at, index.clone()))?;
        }
        for c in 0..self.grid.cols() as i32 {
            let at = (left + c * px + px / 2, top - 12);
            area.draw(&Text::new(c.to_string(), at, index.clone()))?;
        }
        let axis = text_style(14, HPos::Left, VPos::Center);
        area.draw(&Text::new("x ↓  y →", (4, top - 12), axis.clone()))?;
        for (r, c, cell) in self.grid.cells() {
            let (x0, y0) = (left + c as i32 * px, top + r as i32 * px);
            let colour = if cell.is_free() { FREE } else { WALL };
            // A filled rectangle leaves out its far corner's row and column.
            area.draw(&Rectangle::new([(x0, y0), (x0 + px, y0 + px)], colour.filled()))?;
        }

        for layer in &self.trajectories {
            // Repeated points would give the wide stroke's joints no direction (spikes).
            let mut points: Vec<_> = layer.xy.iter().copied().map(Self::pixel).collect();
            points.dedup();
            let style = palette(layer.colour).stroke_width((CELL_PX / 40).max(1));
            area.draw(&PathElement::new(points, style))?;
        }

        let dot = px / 8;
        for layer in &self.subgoals {
            let colour = palette(layer.colour);
            let points: Vec<_> = layer.xy.iter().copied().map(Self::pixel).collect();
            let mut line = points.clone();
            line.dedup();
            area.draw(&PathElement::new(line, colour.stroke_width((CELL_PX / 16).max(1))))?;
            let outline = BLACK.stroke_width(2);
            for (i, &(u, v)) in points.iter().enumerate() {
                if i == 0 {
                    let corners = [(u - dot, v - dot), (u + dot, v + dot)];
                    area.draw(&Rectangle::new(corners, colour.filled()))?;
                    area.draw(&Rectangle::new(corners, outline))?;
                } else {
                    area.draw(&Circle::new((u, v), dot, colour.filled()))?;
                    area.draw(&Circle::new((u, v), dot, outline))?;
                }
            }
            if let [_, .., end] = points[..] {
                area.draw(&Circle::new(end, 2 * dot, colour.stroke_width(3)))?;
            }
        }
        // The legend, in black: what each mark is (the colours tell episodes apart).
        let y = top + self.grid.rows() as i32 * px + 18;
        let ink = BLACK.stroke_width(2);
        area.draw(&PathElement::new(vec![(8, y), (36, y)], ink))?;
        area.draw(&Text::new(self.labels[0].clone(), (42, y), axis.clone()))?;
        area.draw(&PathElement::new(vec![(170, y), (198, y)], BLACK.stroke_width(5)))?;
        area.draw(&Rectangle::new([(166, y - 5), (176, y + 5)], BLACK.filled()))?;
        area.draw(&Circle::new((198, y), 5, BLACK.filled()))?;
        area.draw(&Circle::new((198, y), 10, BLACK.stroke_width(2)))?;
        let plan = format!("{}: ■ its start, ◎ its end", self.labels[1]);
        area.draw(&Text::new(plan, (214, y), axis.clone()))?;
        let note = "units: maze cells (x the row, y the column); colours tell the lines apart";
        area.draw(&Text::new(note, (8, y + 22), axis))?;
        Ok(())
    }
}

/// Learning curves: one line per named series of (step, value) points, on a log₁₀ value axis,
/// with a title, labelled axes and a legend.
pub struct CurveFigure {
    title: String,
    y_label: String,
    series: Vec<Series>,
}

/// `v` to two significant digits, in scientific notation outside [0.01, 10⁴).
fn significant(v: f64) -> String {
    if (0.01..1e4).contains(&v.abs()) {
        let decimals = (1 - v.abs().log10().floor() as i32).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.1e}")
    }
}

/// One named line of a [`CurveFigure`] (values in log₁₀).
struct Series {
    name: String,
    points: Vec<(f64, f64)>,
    colour: usize,
}

impl CurveFigure {
    /// An empty figure titled `title`, its value axis labelled `y_label`.
    pub fn new(title: &str, y_label: &str) -> Self {
        Self { title: title.to_owned(), y_label: y_label.to_owned(), series: Vec::new() }
    }

    /// Adds a series called `name` in palette colour `colour`; non-positive values are left out
    /// (a log axis has no place for them).
    pub fn series(&mut self, name: &str, points: &[(f64, f64)], colour: usize) -> &mut Self {
        let kept = points.iter().filter(|p| p.1 > 0.0 && p.1.is_finite());
        let points = kept.map(|&(x, y)| (x, y.log10())).collect();
        self.series.push(Series { name: name.to_owned(), points, colour });
        self
    }

    /// Writes the PNG (800 × 500). The value axis runs in log₁₀ of the values, its ticks labelled
    /// with the values themselves.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let all = self.series.iter().flat_map(|s| s.points.iter());
        let (mut x1, mut y0, mut y1) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for &(x, y) in all {
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if !y0.is_finite() {
            bail!("{}: no positive values to plot", path.display());
        }
        let pad = ((y1 - y0) * 0.05).max(0.05);
        let (lo, hi) = (y0 - pad, y1 + pad);
        render_png(path, (800, 500), |area| {
            area.fill(&WHITE)?;
            let mut chart = ChartBuilder::on(area)
                .caption(&self.title, (FONT, 22))
                .margin(16)
                .x_label_area_size(44)
                .y_label_area_size(72)
                .build_cartesian_2d(0.0..x1, lo..hi)?;
            chart
                .configure_mesh()
                .x_desc("training step")
                .y_desc(self.y_label.as_str())
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 16))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&|y| significant(10f64.powf(*y)))
                .draw()?;
            for s in &self.series {
                let style = palette(s.colour).stroke_width(2);
                chart
                    .draw_series(LineSeries::new(s.points.iter().copied(), style))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font((FONT, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()?;
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use std::fs::File;

    use hdmi_sim::maps::Maze;

    use super::*;

    /// A decoded RGB8 image.
    struct Decoded {
        width: u32,
        height: u32,
        rgb: Vec<u8>,
    }

    impl Decoded {
        fn read(path: &Path) -> anyhow::Result<Self> {
            let decoder = png::Decoder::new(File::open(path)?);
            let mut reader = decoder.read_info()?;
            let mut buf = vec![0; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buf)?;
            anyhow::ensure!(info.color_type == png::ColorType::Rgb, "{:?}", info.color_type);
            anyhow::ensure!(info.bit_depth == png::BitDepth::Eight, "{:?}", info.bit_depth);
            buf.truncate(info.buffer_size());
            Ok(Self { width: info.width, height: info.height, rgb: buf })
        }

        /// The colour at the pixel of maze position `(x, y)`.
        fn at(&self, xy: [f32; 2]) -> RGBColor {
            let (u, v) = MazeFigure::pixel(xy);
            let i = 3 * (v as usize * self.width as usize + u as usize);
            RGBColor(self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
        }
    }

    // maze2d-umaze, rows top to bottom:
    //   #####
    //   #GOO#
    //   ###O#
    //   #OOO#
    //   #####
    const TRAJECTORY: [[f32; 2]; 4] = [[3.0, 1.0], [3.1, 2.0], [3.0, 3.0], [2.0, 3.0]];
    const SUBGOALS: [[f32; 2]; 3] = [[3.0, 1.0], [3.0, 2.0], [3.0, 3.0]];

    #[test]
    fn umaze_figure_has_walls_floor_and_layers() -> anyhow::Result<()> {
        let maze = Maze::by_name("maze2d-umaze")?;
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("nested/folder/umaze.png");
        let mut figure = MazeFigure::new(&maze.grid, "maze2d-umaze", "paths", "plans");
        figure.trajectory(&TRAJECTORY, 0).subgoals(&SUBGOALS, 3);
        figure.save(&path)?;

        let img = Decoded::read(&path)?;
        let rows = maze.grid.rows() as u32;
        assert_eq!(img.height, MAZE_TOP + rows * CELL_PX + MAZE_BOTTOM);
        assert_eq!(figure.size(), (img.width, img.height));

        // (2, 1) is a wall; (1, 1) is free and far from every layer.
        assert_eq!(img.at([2.0, 1.0]), WALL);
        assert_eq!(img.at([0.0, 0.0]), WALL);
        // Neighbouring walls leave no seam: the last pixel row and column of (0, 0) are wall.
        assert_eq!(img.at([0.49, 0.49]), WALL);
        assert_eq!(img.at([0.49, 2.0]), WALL);
        // Walls end at their cell's edge: (1, 0) is a wall and (1, 1) is free.
        assert_eq!(img.at([1.0, 0.49]), WALL);
        assert_eq!(img.at([1.0, 0.52]), FREE);
        assert_eq!(img.at([1.0, 1.0]), FREE);
        // Every subgoal's pixel has the subgoal colour, drawn over the trajectory.
        for xy in SUBGOALS {
            assert_eq!(img.at(xy), PALETTE[3], "subgoal at {xy:?}");
        }
        // The start is a square: its corner is filled, which a dot's would not be.
        let corner = 0.1;
        assert_eq!(img.at([3.0 - corner, 1.0 - corner]), PALETTE[3]);
        // The trajectory's last segment runs from (3, 3) to (2, 3), away from the subgoals.
        assert_eq!(img.at([2.5, 3.0]), PALETTE[0]);
        Ok(())
    }

    #[test]
    fn x_grows_downward_and_y_rightward() {
        let px = CELL_PX as i32;
        let (l, t) = (MAZE_LEFT as i32, MAZE_TOP as i32);
        assert_eq!(MazeFigure::pixel([0.0, 0.0]), (l + px / 2, t + px / 2));
        assert_eq!(MazeFigure::pixel([2.0, 1.0]), (l + px + px / 2, t + 2 * px + px / 2));
        assert_eq!(MazeFigure::pixel([-0.5, -0.5]), (l, t));
    }

    #[test]
    fn tick_labels_keep_two_significant_digits() {
        let labels: Vec<String> =
            [0.0316, 0.1, 0.5, 3.162, 42.0, 0.00316, 2e5].map(significant).into();
        assert_eq!(labels, ["0.032", "0.10", "0.50", "3.2", "42", "3.2e-3", "2.0e5"]);
    }

    #[test]
    fn palette_wraps_around() {
        assert_eq!(palette(PALETTE.len() + 2), PALETTE[2]);
    }

    #[test]
    fn save_rejects_other_formats_and_names_the_path() -> anyhow::Result<()> {
        let maze = Maze::by_name("maze2d-umaze")?;
        let dir = tempfile::tempdir()?;
        let figure = MazeFigure::new(&maze.grid, "maze2d-umaze", "paths", "plans");

        let jpg = dir.path().join("umaze.jpg");
        let err = figure.save(&jpg).err().map(|e| format!("{e:#}")).unwrap_or_default();
        assert!(err.contains("umaze.jpg") && err.contains(".png"), "{err}");
        assert!(!jpg.exists());

        // A parent that is a file cannot become a folder.
        let file = dir.path().join("plain-file");
        std::fs::write(&file, b"")?;
        let under_file = file.join("umaze.png");
        let err = figure.save(&under_file).err().map(|e| format!("{e:#}")).unwrap_or_default();
        assert!(err.contains("plain-file"), "{err}");

        // The encoder's own failure (the target is a folder) names the path too.
        let folder = dir.path().join("folder.png");
        std::fs::create_dir(&folder)?;
        let err = figure.save(&folder).err().map(|e| format!("{e:#}")).unwrap_or_default();
        assert!(err.contains("folder.png"), "{err}");
        Ok(())
    }
}
