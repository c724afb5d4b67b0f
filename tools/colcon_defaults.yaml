# Copy into the workspace root (beside src/) so that a plain `colcon build` / `colcon list` finds both
# packages: colcon does not crawl into a folder that is itself a package (this repository's root is
# airloop_ros), so msg_defs/ must be named as a base path of its own. See docs/install.md.
build:
  base-paths: [src, src/airloop/msg_defs]
list:
  base-paths: [src, src/airloop/msg_defs]
test:
  base-paths: [src, src/airloop/msg_defs]
