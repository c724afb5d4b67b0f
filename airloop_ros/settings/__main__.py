"""``python -m airloop_ros.settings > airloop_ros/config/airloop.yaml``: the parameter file, regenerated."""

from airloop_ros.settings import yaml_text

print(yaml_text(), end="")
