# The paper's setup: two FR3 arms, right base from the reference code's transform.
defaults:
  - robot_schema
  - _self_
mjcf: assets/fr3/dual_fr3.xml  # relative to the project root
right_base: null
dtype: float32
