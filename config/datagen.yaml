# Synthetic training data (python -m offline.sim.datagen): rendering and domain randomization.
# Ranges are [low, high], sampled uniformly per image. Every randomization section has an
# `enabled` switch; disabled, it falls back to a fixed nominal value (nominal KUKA colours,
# a plain grey room, two fixed lights, no distractors, the calibrated camera, a clean image).
# Lengths in metres, angles in degrees unless the key says otherwise.

render:
  width: 128                # network input size: images are rendered at this size directly
  height: 128
  camera: config/camera.yaml  # calibrated camera (intrinsics + extrinsics in the base frame)
  crop: workspace           # workspace: square crop around the workspace (what the runtime feeds the net); full: whole image
  tool: gripper             # end effector on the flange: gripper | none
  mesh_reduction: 0.8       # fraction of robot mesh triangles removed for rendering (0: full visual meshes;
                            # 0.8 leaves ~7k triangles: link masks IoU 0.99 vs full meshes at 128x128)
  store_depth: false        # also store depth (uint16 mm) in the shards
  shard_size: 1000          # images per shard file
  visibility_samples: 200   # surface samples per link for the visibility labels
  supersample: 1            # 2: render at 2x and area-average down, anti-aliased like the runtime's resize of a
                            # real 640x480 frame (masks, depth: one sample per pixel; ~0.6x the speed); the shipped
                            # model's data uses 2 (offline.learn.pipeline)
  max_distractors: 16       # object slots in the scene (count[1] + occluders[1] must fit)

poses:
  check_self_collision: true  # reject poses where non-adjacent links (convex hulls) collide
  check_floor: true           # reject poses where a link (not the base) dips below the floor
  floor_clearance: 0.01
  self_clearance: 0.0
  limit_margin_deg: 0.0       # keep this far inside the URDF limits
  ranges_deg: null            # optional per-joint [lo, hi] (null entries: the limits), e.g. [null, null, null, null, null, [-180, 180]]

camera_jitter:              # calibration error of the real camera
  enabled: true
  translation: 0.01         # +- per axis
  rotation_deg: 0.5         # +- per axis (camera frame)
  focal_rel: 0.01           # +- relative, same factor on fx and fy
  principal_px: 2.0         # +- pixels (calibrated 640x480 image) on cx and cy

distractors:
  enabled: true
  count: [2, 9]             # background objects around the robot
  shapes: [box, sphere, cylinder, capsule]
  size: [0.04, 0.35]        # half extent / radius
  region_radius: [0.45, 2.6]  # horizontal distance from the base
  floating_prob: 0.3        # else resting on the floor
  occluders: [1, 2]         # objects between the camera and the arm (hide parts of links)
  occluder_prob: 0.5        # fraction of images that get occluders
  occluder_size: [0.03, 0.12]
  occluder_position: [0.3, 0.85]  # where on the camera-to-link ray (0 camera, 1 link)
  textured_prob: 0.4

robot_color:
  enabled: true
  intensity: [0.55, 1.3]    # factor on the nominal RAL 2003 orange / RAL 7022 grey
  hue_shift_deg: 8.0
  saturation: [0.75, 1.1]
  per_link_intensity: 0.08
  specular: [0.05, 0.6]
  shininess: [0.1, 0.8]

scene_color:
  enabled: true
  intensity: [0.35, 1.25]   # factor on floor, wall and object colours
  saturation: [0.0, 0.7]    # of plain (untextured) floors and walls
  tint: 0.5                 # how far a texture's tint may move from white

textures:
  enabled: true
  kinds: [noise, checker, gradient, stripes]  # procedural, made with numpy
  bank_size: 48             # made once per process from the seed, reassigned per image
  resolution: 128
  prob: 0.85                # floor / wall textured (else plain colour)
  repeat: [0.4, 3.0]        # repetitions per metre

room:
  enabled: true
  wall_distance: [1.4, 4.0] # from the base; the camera always stays inside the room
  wall_height: [2.2, 4.0]
  walls: [2, 4]             # of the four walls, those behind the robot first

lights:
  enabled: true
  count: [1, 4]
  radius: [0.5, 4.0]        # horizontal distance from the base
  height: [1.0, 3.5]
  total_intensity: [0.7, 1.8]   # diffuse, split among the lights
  ambient: [0.15, 0.5]
  specular: [0.0, 0.4]
  directional_prob: 0.3     # else spot lights aimed at the robot
  color_temperature: 0.15   # max warm / cold tint
  shadow_prob: 0.0          # shadows cost one extra pass per light
  shadow_size: 1024         # shadow map texels per side (256 renders ~1.5x faster, with coarser shadow edges)

noise:
  enabled: true
  prob: 0.8
  sigma: [1.0, 8.0]         # gaussian, 8-bit levels

blur:
  enabled: true
  prob: 0.35
  sigma: [0.3, 1.2]         # gaussian, pixels
