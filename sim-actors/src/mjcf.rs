//! MJCF for a Maze2D map, as D4RL's `point_maze` builds it (reference/maze2d.md §1.3 and §2).
//!
//! One deviation in form, none in physics: D4RL's `compiler coordinate="local"` is omitted because
//! MuJoCo ≥ 2.3.3 removed the attribute (local coordinates are the only kind left).

use std::fmt::Write;

use crate::maps::{Cell, Grid};

/// Name of the particle's x slide joint (along the grid rows).
pub const JOINT_X: &str = "ball_x";
/// Name of the particle's y slide joint (along the grid columns).
pub const JOINT_Y: &str = "ball_y";

/// The MJCF document the env loads for `grid`.
pub fn maze_xml(name: &str, grid: &Grid) -> String {
    let mut walls = String::new();
    for (r, c, cell) in grid.cells() {
        if cell == Cell::Wall {
            // Wall cell (r, c) is a box centred at (r + 1, c + 1, 0), half-sizes (0.5, 0.5, 0.2).
            let _ = writeln!(
                walls,
                r#"    <geom conaffinity="1" type="box" name="wall_{r}_{c}" material="wall" pos="{}.0 {}.0 0" size="0.5 0.5 0.2"/>"#,
                r + 1,
                c + 1
            );
        }
    }
    format!(
        r#"<mujoco model="{name}">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <asset>
    <texture type="2d" name="groundplane" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="100" height="100"/>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1=".4 .6 .8" rgb2="0 0 0" width="800" height="800" mark="random" markrgb="1 1 1"/>
    <material name="groundplane" texture="groundplane" texrepeat="20 20"/>
    <material name="wall" rgba=".7 .5 .3 1"/>
    <material name="target" rgba=".6 .3 .3 1"/>
  </asset>
  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <map znear=".01"/>
    <quality shadowsize="2048"/>
  </visual>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0" material="groundplane"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" rgba="0.0 0.0 1.0 0.0" contype="1"/>
      <site name="particle_site" pos="0.0 0.0 0" size="0.2" rgba="0.3 0.6 0.3 1"/>
      <joint name="{JOINT_X}" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="{JOINT_Y}" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    <site name="target_site" pos="0.0 0.0 0" size="0.2" material="target"/>
{walls}  </worldbody>
  <actuator>
    <motor joint="{JOINT_X}" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="{JOINT_Y}" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
    )
}
