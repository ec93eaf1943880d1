//! Figures as PNG files, drawn with `plotters` into an RGB bitmap (no text: the build has no font
//! features, since these machines have no system fonts).
//!
//! - [`MazeFigure`]: a Maze2D map with trajectories and subgoal sequences (the HDMI paper's Fig. 8);
//! - [`PALETTE`]: the fixed colours that layers pick by index;
//! - `render_png`: the one place that opens a bitmap, runs a drawing and writes the file, for every
//!   figure kind;
//! - [`CurveFigure`]: learning curves on a log axis.

use std::path::Path;

use anyhow::{Context, bail};
use hdmi_sim::maps::Grid;
use plotters::coord::Shift;
use plotters::prelude::*;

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
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    draw(&root)
        .and_then(|()| root.present())
        .with_context(|| format!("writing the figure {}", path.display()))
}

/// A polyline in maze units with its palette index.
#[derive(Clone, Debug)]
struct Layer {
    xy: Vec<[f32; 2]>,
    colour: usize,
}

/// A Maze2D map (walls dark grey, floor white, [`CELL_PX`] pixels per cell, row 0 at the top and
/// column 0 at the left, so `x` grows downward and `y` rightward) with trajectories and subgoal
/// sequences drawn over it. Trajectories are drawn first and subgoals over them, each kind in the
/// order added.
#[derive(Clone, Debug)]
pub struct MazeFigure {
    grid: Grid,
    trajectories: Vec<Layer>,
    subgoals: Vec<Layer>,
}

impl MazeFigure {
    /// An empty figure of the map `grid`.
    pub fn new(grid: &Grid) -> Self {
        Self { grid: grid.clone(), trajectories: Vec::new(), subgoals: Vec::new() }
    }

    /// The image size in pixels, (width, height) = (cols, rows) × [`CELL_PX`].
    pub fn size(&self) -> (u32, u32) {
        (self.grid.cols() as u32 * CELL_PX, self.grid.rows() as u32 * CELL_PX)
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
    /// `[r − 0.5, r + 0.5] × [c − 0.5, c + 0.5]`.
    fn pixel([x, y]: [f32; 2]) -> (i32, i32) {
        let px = CELL_PX as f32;
        (((y + 0.5) * px).round() as i32, ((x + 0.5) * px).round() as i32)
    }

    fn draw(&self, area: &DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult {
        let px = CELL_PX as i32;
        area.fill(&FREE)?;
        for (r, c, cell) in self.grid.cells() {
            if !cell.is_free() {
                let (x0, y0) = (c as i32 * px, r as i32 * px);
                // A filled rectangle leaves out its far corner's row and column.
                area.draw(&Rectangle::new([(x0, y0), (x0 + px, y0 + px)], WALL.filled()))?;
            }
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
        Ok(())
    }
}

/// Learning curves: one line per series of (step, value) points, value on a log₁₀ axis, each
/// series scaled into the same frame (no text: see the module docs; the report names the colours).
pub struct CurveFigure {
    series: Vec<(Vec<(f64, f64)>, usize)>,
}

impl CurveFigure {
    /// An empty figure.
    pub fn new() -> Self {
        Self { series: Vec::new() }
    }

    /// Adds a series in palette colour `colour`; non-positive values are left out.
    pub fn series(&mut self, points: &[(f64, f64)], colour: usize) -> &mut Self {
        let kept = points.iter().filter(|p| p.1 > 0.0).map(|&(x, y)| (x, y.log10())).collect();
        self.series.push((kept, colour));
        self
    }

    /// Writes the PNG (640 × 400).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let all = self.series.iter().flat_map(|s| s.0.iter());
        let (mut x1, mut y0, mut y1) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for &(x, y) in all {
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if !y0.is_finite() {
            bail!("{}: no positive values to plot", path.display());
        }
        let pad = ((y1 - y0) * 0.05).max(1e-3);
        render_png(path, (640, 400), |area| {
            area.fill(&WHITE)?;
            let mut chart = ChartBuilder::on(area)
                .margin(16)
                .build_cartesian_2d(0.0..x1, (y0 - pad)..(y1 + pad))?;
            chart
                .plotting_area()
                .draw(&Rectangle::new([(0.0, y0 - pad), (x1, y1 + pad)], BLACK.stroke_width(1)))?;
            for (points, colour) in &self.series {
                let style = palette(*colour).stroke_width(2);
                chart.draw_series(std::iter::once(PathElement::new(points.clone(), style)))?;
            }
            Ok(())
        })
    }
}

impl Default for CurveFigure {
    fn default() -> Self {
        Self::new()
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
        let mut figure = MazeFigure::new(&maze.grid);
        figure.trajectory(&TRAJECTORY, 0).subgoals(&SUBGOALS, 3);
        figure.save(&path)?;

        let img = Decoded::read(&path)?;
        let (cols, rows) = (maze.grid.cols() as u32, maze.grid.rows() as u32);
        assert_eq!((img.width, img.height), (cols * CELL_PX, rows * CELL_PX));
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
        assert_eq!(MazeFigure::pixel([0.0, 0.0]), (px / 2, px / 2));
        assert_eq!(MazeFigure::pixel([2.0, 1.0]), (px + px / 2, 2 * px + px / 2));
        assert_eq!(MazeFigure::pixel([-0.5, -0.5]), (0, 0));
    }

    #[test]
    fn palette_wraps_around() {
        assert_eq!(palette(PALETTE.len() + 2), PALETTE[2]);
    }

    #[test]
    fn save_rejects_other_formats_and_names_the_path() -> anyhow::Result<()> {
        let maze = Maze::by_name("maze2d-umaze")?;
        let dir = tempfile::tempdir()?;
        let figure = MazeFigure::new(&maze.grid);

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
