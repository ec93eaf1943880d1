//! The Maze2D maps: D4RL's character grids (reference/maze2d.md §1.2), the long-horizon tiled maps
//! of DESIGN.md §4, their time limits and reference scores.
//!
//! Coordinates follow D4RL (§1.1): a state's `(x, y)` are the grid's `(row, col)` as floats, one cell
//! per unit, and the integer `(r, c)` is the nominal location of cell `(r, c)` (0.2 off its true
//! centre, a D4RL quirk that is kept).
//!
//! Every map exists with the sparse reward (D4RL's default: 1 within 0.5 of the goal) and, with the
//! suffix `-dense`, with the dense reward exp(−distance).

use crate::error::{Error, Result};

/// One grid cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// `#`: a 1 × 1 × 0.4 wall box.
    Wall,
    /// `O`, space or `0`: free floor.
    Empty,
    /// `G`: free floor holding the map's fixed goal.
    Goal,
}

impl Cell {
    /// True for cells the ball may occupy.
    pub fn is_free(self) -> bool {
        self != Cell::Wall
    }
}

/// A rectangular character grid, indexed `[row][col]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grid {
    rows: usize,
    cols: usize,
    cells: Vec<Cell>,
}

impl Grid {
    /// Parses rows of `#`, `O`/space/`0` and `G` characters, one string per row.
    pub fn parse(lines: &[&str]) -> Result<Self> {
        let rows = lines.len();
        let cols = lines.first().map_or(0, |l| l.chars().count());
        if rows == 0 || cols == 0 {
            return Err(Error::BadMaze("the grid is empty".into()));
        }
        let mut cells = Vec::with_capacity(rows * cols);
        for (r, line) in lines.iter().enumerate() {
            if line.chars().count() != cols {
                return Err(Error::BadMaze(format!(
                    "row {r} has {} cells, row 0 has {cols}",
                    line.chars().count()
                )));
            }
            for (c, ch) in line.chars().enumerate() {
                cells.push(match ch {
                    '#' => Cell::Wall,
                    'O' | ' ' | '0' => Cell::Empty,
                    'G' => Cell::Goal,
                    other => {
                        return Err(Error::BadMaze(format!(
                            "unknown cell '{other}' at ({r}, {c})"
                        )));
                    }
                });
            }
        }
        Ok(Self { rows, cols, cells })
    }

    /// Number of rows (the range of the first coordinate).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (the range of the second coordinate).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The cell at `(row, col)`; out-of-bounds reads as a wall.
    pub fn get(&self, row: i64, col: i64) -> Cell {
        if row < 0 || col < 0 || row as usize >= self.rows || col as usize >= self.cols {
            Cell::Wall
        } else {
            self.cells[row as usize * self.cols + col as usize]
        }
    }

    fn set(&mut self, row: usize, col: usize, cell: Cell) {
        self.cells[row * self.cols + col] = cell;
    }

    /// The fewest moves (to a neighbouring free cell, four neighbours) from `from` to every cell,
    /// row-major; `None` for walls and cells it cannot reach.
    pub fn moves_from(&self, from: (usize, usize)) -> Vec<Option<usize>> {
        let mut moves = vec![None; self.cells.len()];
        if !self.get(from.0 as i64, from.1 as i64).is_free() {
            return moves;
        }
        moves[from.0 * self.cols + from.1] = Some(0);
        let mut queue = std::collections::VecDeque::from([from]);
        while let Some((r, c)) = queue.pop_front() {
            let here = moves[r * self.cols + c].unwrap_or(0);
            for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nr, nc) = (r as i64 + dr, c as i64 + dc);
                if self.get(nr, nc).is_free() {
                    let i = nr as usize * self.cols + nc as usize;
                    if moves[i].is_none() {
                        moves[i] = Some(here + 1);
                        queue.push_back((nr as usize, nc as usize));
                    }
                }
            }
        }
        moves
    }

    /// Whether a straight run of free cells (one row or one column) joins `a` and `b`.
    pub fn straight_corridor(&self, a: (usize, usize), b: (usize, usize)) -> bool {
        let free = |r: usize, c: usize| self.get(r as i64, c as i64).is_free();
        if a.0 == b.0 {
            (a.1.min(b.1)..=a.1.max(b.1)).all(|c| free(a.0, c))
        } else if a.1 == b.1 {
            (a.0.min(b.0)..=a.0.max(b.0)).all(|r| free(r, a.1))
        } else {
            false
        }
    }

    /// All cells in row-major order with their coordinates.
    pub fn cells(&self) -> impl Iterator<Item = (usize, usize, Cell)> + '_ {
        self.cells.iter().enumerate().map(|(i, &cell)| (i / self.cols, i % self.cols, cell))
    }

    /// The `G` cells, row-major.
    pub fn goal_cells(&self) -> Vec<(usize, usize)> {
        self.cells().filter(|c| c.2 == Cell::Goal).map(|(r, c, _)| (r, c)).collect()
    }

    /// D4RL's `empty_and_goal_locations`: the empty cells row-major, then the goal cell(s).
    pub fn empty_and_goal_cells(&self) -> Vec<(usize, usize)> {
        let mut cells: Vec<_> =
            self.cells().filter(|c| c.2 == Cell::Empty).map(|(r, c, _)| (r, c)).collect();
        cells.extend(self.goal_cells());
        cells
    }

    /// The grid as text, one line per row.
    pub fn to_text(&self) -> String {
        let mut s = String::with_capacity(self.rows * (self.cols + 1));
        for r in 0..self.rows {
            for c in 0..self.cols {
                s.push(match self.cells[r * self.cols + c] {
                    Cell::Wall => '#',
                    Cell::Empty => 'O',
                    Cell::Goal => 'G',
                });
            }
            s.push('\n');
        }
        s
    }

    /// The long-horizon map of DESIGN.md §4: `tiles` copies side by side along the columns, every
    /// other copy mirrored left–right so corridors line up, neighbouring copies sharing their border
    /// column, which is opened at every row where the cells on both sides of it are free. Only the
    /// last copy keeps its `G`.
    pub fn tiled(&self, tiles: usize) -> Self {
        let stride = self.cols - 1;
        let cols = self.cols + (tiles - 1) * stride;
        let mut out = Self { rows: self.rows, cols, cells: vec![Cell::Wall; self.rows * cols] };
        for tile in 0..tiles {
            for r in 0..self.rows {
                for c in 0..self.cols {
                    let src = if tile % 2 == 1 { self.cols - 1 - c } else { c };
                    let mut cell = self.cells[r * self.cols + src];
                    if cell == Cell::Goal && tile + 1 < tiles {
                        cell = Cell::Empty;
                    }
                    // The shared border column belongs to both tiles: a wall stays unless both sides
                    // open it below.
                    let col = tile * stride + c;
                    if !(c == 0 && tile > 0) {
                        out.set(r, col, cell);
                    }
                }
            }
        }
        for tile in 1..tiles {
            let wall = tile * stride;
            for r in 0..self.rows {
                let (left, right) =
                    (out.get(r as i64, wall as i64 - 1), out.get(r as i64, wall as i64 + 1));
                if left.is_free() && right.is_free() && r > 0 && r + 1 < self.rows {
                    out.set(r, wall, Cell::Empty);
                }
            }
        }
        out
    }
}

/// Which reward the env pays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// 1.0 when ‖position − target‖ ≤ 0.5, else 0.0.
    Sparse,
    /// exp(−‖position − target‖).
    Dense,
}

impl RewardKind {
    /// The reward for a ball at `pos` with the goal at `target`.
    #[inline]
    pub fn reward(self, pos: [f64; 2], target: [f64; 2]) -> f64 {
        let d = ((pos[0] - target[0]).powi(2) + (pos[1] - target[1]).powi(2)).sqrt();
        match self {
            RewardKind::Sparse => {
                if d <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            RewardKind::Dense => (-d).exp(),
        }
    }
}

/// One of D4RL's base layouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// OPEN, 5 × 7.
    Open,
    /// U_MAZE, 5 × 5.
    UMaze,
    /// MEDIUM_MAZE, 8 × 8.
    Medium,
    /// LARGE_MAZE, 9 × 12.
    Large,
    /// U_MAZE_EVAL.
    UMazeEval,
    /// MEDIUM_MAZE_EVAL.
    MediumEval,
    /// LARGE_MAZE_EVAL.
    LargeEval,
}

impl Layout {
    /// The character grid (reference/maze2d.md §1.2).
    pub fn lines(self) -> &'static [&'static str] {
        match self {
            Layout::Open => &["#######", "#OOOOO#", "#OOGOO#", "#OOOOO#", "#######"],
            Layout::UMaze => &["#####", "#GOO#", "###O#", "#OOO#", "#####"],
            Layout::UMazeEval => &["#####", "#OOG#", "#O###", "#OOO#", "#####"],
            Layout::Medium => &[
                "########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OG#",
                "########",
            ],
            Layout::MediumEval => &[
                "########", "#OOOOOG#", "#O#O##O#", "#OOOO#O#", "###OO###", "#OOOOOO#", "#OO##OO#",
                "########",
            ],
            Layout::Large => &[
                "############",
                "#OOOO#OOOOO#",
                "#O##O#O#O#O#",
                "#OOOOOO#OOO#",
                "#O####O###O#",
                "#OO#O#OOOOO#",
                "##O#O#O#O###",
                "#OO#OOO#OGO#",
                "############",
            ],
            Layout::LargeEval => &[
                "############",
                "#OO#OOO#OGO#",
                "##O###O#O#O#",
                "#OO#O#OOOOO#",
                "#O##O#OO##O#",
                "#OOOOOO#OOO#",
                "#O##O#O#O###",
                "#OOOO#OOOOO#",
                "############",
            ],
        }
    }
}

/// The static description of a named map (without reward suffix).
#[derive(Clone, Copy, Debug)]
pub struct MapSpec {
    /// The name users type, e.g. `maze2d-umaze`.
    pub name: &'static str,
    /// The D4RL id it reproduces, if any (`maze2d-umaze-v1`).
    pub d4rl_id: Option<&'static str>,
    /// The base layout.
    pub layout: Layout,
    /// Copies of the layout side by side (1 for D4RL's maps).
    pub tiles: usize,
    /// Episode length limit of the base layout (multiplied by `tiles`).
    pub base_time_limit: usize,
    /// Bumped whenever the map's definition (its grid, goal or start cells) changes: the specs
    /// of the tasks that run on it carry it, so their content keys change with the map. 0 for
    /// D4RL's maps; 1 for the long-horizon maps since their goal moved far from the start tile.
    pub revision: u32,
    /// Whether D4RL's published reference scores normalize this map's returns. False for
    /// `maze2d-open`: its published values come from D4RL's v0 env and cannot be reproduced by the
    /// v1 semantics every map here follows (see `ref_scores`).
    pub d4rl_normalizes: bool,
}

/// Every map, in the order `hdmi env list` shows them.
pub const MAPS: &[MapSpec] = &[
    MapSpec {
        name: "maze2d-open",
        d4rl_id: Some("maze2d-open-v0"),
        layout: Layout::Open,
        tiles: 1,
        base_time_limit: 150,
        revision: 0,
        d4rl_normalizes: false,
    },
    MapSpec {
        name: "maze2d-umaze",
        d4rl_id: Some("maze2d-umaze-v1"),
        layout: Layout::UMaze,
        tiles: 1,
        base_time_limit: 300,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-medium",
        d4rl_id: Some("maze2d-medium-v1"),
        layout: Layout::Medium,
        tiles: 1,
        base_time_limit: 600,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-large",
        d4rl_id: Some("maze2d-large-v1"),
        layout: Layout::Large,
        tiles: 1,
        base_time_limit: 800,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-eval-umaze",
        d4rl_id: Some("maze2d-eval-umaze-v1"),
        layout: Layout::UMazeEval,
        tiles: 1,
        base_time_limit: 300,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-eval-medium",
        d4rl_id: Some("maze2d-eval-medium-v1"),
        layout: Layout::MediumEval,
        tiles: 1,
        base_time_limit: 600,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-eval-large",
        d4rl_id: Some("maze2d-eval-large-v1"),
        layout: Layout::LargeEval,
        tiles: 1,
        base_time_limit: 800,
        revision: 0,
        d4rl_normalizes: true,
    },
    MapSpec {
        name: "maze2d-umaze-3",
        d4rl_id: None,
        layout: Layout::UMaze,
        tiles: 3,
        base_time_limit: 300,
        revision: 1,
        d4rl_normalizes: false,
    },
    MapSpec {
        name: "maze2d-medium-2",
        d4rl_id: None,
        layout: Layout::Medium,
        tiles: 2,
        base_time_limit: 600,
        revision: 1,
        d4rl_normalizes: false,
    },
    MapSpec {
        name: "maze2d-large-2",
        d4rl_id: None,
        layout: Layout::Large,
        tiles: 2,
        base_time_limit: 800,
        revision: 1,
        d4rl_normalizes: false,
    },
];

/// A map ready to simulate: grid, goal, where resets start, reward and time limit.
#[derive(Clone, Debug)]
pub struct Maze {
    /// Full name, with `-dense` when the reward is dense.
    pub name: String,
    /// The static description.
    pub spec: MapSpec,
    /// The reward the env pays.
    pub reward: RewardKind,
    /// The (possibly tiled) grid.
    pub grid: Grid,
    /// The fixed goal cell (D4RL's default target), as exact integers.
    pub goal: (usize, usize),
    /// Cells a reset may start in: D4RL's empty-then-goal list, restricted to the first tile on
    /// tiled maps (DESIGN.md §4: "start region: the first tile").
    pub reset_cells: Vec<(usize, usize)>,
    /// Cells a random target (`set_target`) may be drawn from: every free cell.
    pub target_cells: Vec<(usize, usize)>,
    /// Episode length limit.
    pub time_limit: usize,
}

impl Maze {
    /// Looks a map up by name (`maze2d-umaze`, `maze2d-large-2-dense`, …).
    pub fn by_name(name: &str) -> Result<Self> {
        let (base, reward) = match name.strip_suffix("-dense") {
            Some(base) => (base, RewardKind::Dense),
            None => (name, RewardKind::Sparse),
        };
        let spec = MAPS.iter().find(|m| m.name == base).ok_or_else(|| Error::UnknownMap {
            name: name.to_owned(),
            known: Self::names().join(", "),
        })?;
        Ok(Self::from_spec(*spec, reward))
    }

    /// Every map name, sparse then dense.
    pub fn names() -> Vec<String> {
        let sparse = MAPS.iter().map(|m| m.name.to_owned());
        let dense = MAPS.iter().map(|m| format!("{}-dense", m.name));
        sparse.chain(dense).collect()
    }

    /// Every map, sparse then dense.
    pub fn all() -> Vec<Self> {
        [RewardKind::Sparse, RewardKind::Dense]
            .into_iter()
            .flat_map(|reward| MAPS.iter().map(move |spec| Self::from_spec(*spec, reward)))
            .collect()
    }

    fn from_spec(spec: MapSpec, reward: RewardKind) -> Self {
        let base = Grid::parse(spec.layout.lines()).expect("built-in layouts parse");
        let grid = if spec.tiles > 1 { far_goal(base.tiled(spec.tiles), &base) } else { base };
        let goal = grid.goal_cells()[0];
        let name = match reward {
            RewardKind::Sparse => spec.name.to_owned(),
            RewardKind::Dense => format!("{}-dense", spec.name),
        };
        let target_cells = grid.empty_and_goal_cells();
        let mut maze = Self {
            name,
            spec,
            reward,
            grid,
            goal,
            reset_cells: Vec::new(),
            target_cells: target_cells.clone(),
            time_limit: spec.base_time_limit * spec.tiles,
        };
        maze.reset_cells =
            target_cells.into_iter().filter(|&(_, c)| maze.tile_of_col(c) == 0).collect();
        maze
    }

    /// The goal as a continuous target.
    pub fn goal_xy(&self) -> [f64; 2] {
        [self.goal.0 as f64, self.goal.1 as f64]
    }

    /// Number of tiles (1 for D4RL's maps).
    pub fn tiles(&self) -> usize {
        self.spec.tiles
    }

    /// Which tile a grid column lies in (a shared border column counts to the tile on its right).
    pub fn tile_of_col(&self, col: usize) -> usize {
        let base_cols = self.spec.layout.lines()[0].len();
        (col / (base_cols - 1)).min(self.spec.tiles - 1)
    }

    /// The free cells of the tiles `lo..=hi`.
    pub fn cells_in_tiles(&self, lo: usize, hi: usize) -> Vec<(usize, usize)> {
        let in_range = |c: usize| (lo..=hi).contains(&self.tile_of_col(c));
        self.target_cells.iter().copied().filter(|&(_, c)| in_range(c)).collect()
    }
}

/// The long-horizon map `tiled` (tiles of `base`, the last one holding its `G`) with its goal
/// moved where DESIGN.md §4 asks: to the last tile's free cell farthest, on average, from the
/// start region (the first tile's free cells, a shared border column counting to the tile on its
/// right), among the cells no straight corridor joins to a start cell; the first such cell in
/// row-major order on a tie. The mirrored goal lies next to a seam, a few moves from the start.
fn far_goal(mut tiled: Grid, base: &Grid) -> Grid {
    let stride = base.cols - 1;
    let tiles = (tiled.cols - 1) / stride;
    let free: Vec<(usize, usize)> =
        tiled.cells().filter(|c| c.2.is_free()).map(|(r, c, _)| (r, c)).collect();
    let starts: Vec<(usize, usize)> = free.iter().copied().filter(|&(_, c)| c < stride).collect();
    let mut best: Option<((usize, usize), usize)> = None;
    for &cell in free.iter().filter(|&&(_, c)| c > (tiles - 1) * stride) {
        if starts.iter().any(|&s| tiled.straight_corridor(s, cell)) {
            continue;
        }
        let moves = tiled.moves_from(cell);
        let Some(total) =
            starts.iter().map(|&(r, c)| moves[r * tiled.cols + c]).sum::<Option<usize>>()
        else {
            continue;
        };
        if best.is_none_or(|(_, b)| total > b) {
            best = Some((cell, total));
        }
    }
    if let Some(((r, c), _)) = best {
        for (gr, gc) in tiled.goal_cells() {
            tiled.set(gr, gc, Cell::Empty);
        }
        tiled.set(r, c, Cell::Goal);
    }
    tiled
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_cell_counts_match_d4rl() {
        // reference/maze2d.md §1.2: U-maze 7, Medium 26, Large 46 free cells.
        for (name, free) in
            [("maze2d-umaze", 7), ("maze2d-medium", 26), ("maze2d-large", 46), ("maze2d-open", 15)]
        {
            let m = Maze::by_name(name).unwrap();
            assert_eq!(m.target_cells.len(), free, "{name}");
            assert_eq!(m.reset_cells.len(), free, "{name}");
        }
    }

    #[test]
    fn goals_match_d4rl() {
        for (name, goal) in [
            ("maze2d-umaze", (1, 1)),
            ("maze2d-medium", (6, 6)),
            ("maze2d-large", (7, 9)),
            ("maze2d-open", (2, 3)),
            ("maze2d-eval-umaze", (1, 3)),
            ("maze2d-eval-medium", (1, 6)),
            ("maze2d-eval-large", (1, 9)),
        ] {
            assert_eq!(Maze::by_name(name).unwrap().goal, goal, "{name}");
        }
    }

    #[test]
    fn umaze_3_tiles_mirror_and_open_the_shared_walls() {
        let m = Maze::by_name("maze2d-umaze-3").unwrap();
        // The goal: the last tile's cell farthest from the first tile with no straight corridor
        // to it (the mirrored goal (1, 9) has one, along row 1).
        let expected = "\
#############
#OOOOOOOOOOO#
###OOO#####G#
#OOOOOOOOOOO#
#############
";
        assert_eq!(m.grid.to_text(), expected);
        assert_eq!(m.goal, (2, 11));
        assert_eq!(m.time_limit, 900);
        // Resets start in the first tile only (columns 0..4).
        assert!(m.reset_cells.iter().all(|&(_, c)| c < 4));
        assert_eq!(m.tile_of_col(4), 1);
        assert_eq!(m.tile_of_col(12), 2);
    }

    #[test]
    fn two_tile_maps_keep_one_goal_in_the_last_tile() {
        for name in ["maze2d-medium-2", "maze2d-large-2"] {
            let m = Maze::by_name(name).unwrap();
            assert_eq!(m.grid.goal_cells().len(), 1, "{name}");
            assert_eq!(m.tile_of_col(m.goal.1), 1, "{name}");
            // Border rows and columns stay walls.
            for c in 0..m.grid.cols() {
                assert_eq!(m.grid.get(0, c as i64), Cell::Wall);
                assert_eq!(m.grid.get(m.grid.rows() as i64 - 1, c as i64), Cell::Wall);
            }
        }
        let m = Maze::by_name("maze2d-medium-2").unwrap();
        assert_eq!((m.grid.rows(), m.grid.cols()), (8, 15));
        assert_eq!(m.time_limit, 1200);
    }

    #[test]
    fn long_horizon_maps_are_twice_as_long_with_no_straight_corridor_to_the_goal() {
        // The mean fewest moves from a reset cell to the goal cell (DESIGN.md §4).
        let mean_moves = |m: &Maze| {
            let moves = m.grid.moves_from(m.goal);
            let total: usize =
                m.reset_cells.iter().map(|&(r, c)| moves[r * m.grid.cols() + c].unwrap()).sum();
            total as f64 / m.reset_cells.len() as f64
        };
        for (long, base, expected) in [
            ("maze2d-umaze-3", "maze2d-umaze", 10.0),
            ("maze2d-medium-2", "maze2d-medium", 13.88),
            ("maze2d-large-2", "maze2d-large", 25.65),
        ] {
            let (m, b) = (Maze::by_name(long).unwrap(), Maze::by_name(base).unwrap());
            let (ours, theirs) = (mean_moves(&m), mean_moves(&b));
            assert!(ours >= 2.0 * theirs, "{long}: {ours} moves against {base}'s {theirs}");
            assert!((ours - expected).abs() < 0.01, "{long}: {ours}");
            for &start in &m.reset_cells {
                assert!(!m.grid.straight_corridor(start, m.goal), "{long}: from {start:?}");
            }
            assert_eq!(m.grid.goal_cells(), [m.goal], "{long}: one goal");
        }
        // The base maps: every free cell starts; D4RL's medium is 6.35 moves on average.
        let medium = Maze::by_name("maze2d-medium").unwrap();
        assert!((mean_moves(&medium) - 6.35).abs() < 0.01);
    }

    #[test]
    fn unknown_names_list_the_known_ones() {
        let err = Maze::by_name("maze2d-huge").unwrap_err().to_string();
        assert!(err.contains("maze2d-huge") && err.contains("maze2d-umaze-3"), "{err}");
    }

    #[test]
    fn rewards() {
        let s = RewardKind::Sparse;
        assert_eq!(s.reward([1.0, 1.5], [1.0, 1.0]), 1.0);
        assert_eq!(s.reward([1.0, 1.5000001], [1.0, 1.0]), 0.0);
        assert!((RewardKind::Dense.reward([4.0, 5.0], [1.0, 1.0]) - (-5.0f64).exp()).abs() < 1e-12);
    }
}
