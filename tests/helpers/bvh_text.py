"""BVH text for the parser tests: a two-joint skeleton (Hips, Chest) whose root channels and frame header are
filled in with str.format."""

TWO_JOINTS = """HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS {channels}
  JOINT Chest
  {{
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {{
      OFFSET 0 10 0
    }}
  }}
}}
MOTION
Frames: {frames}
Frame Time: {frame_time}
"""
