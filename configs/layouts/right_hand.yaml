# Hand layout: which marker IDs sit on which segment, which joints are reported.
# SPEC §5. Edit freely (IDs, segments, joints, DOFs, limits); no code changes needed.
#
# Convention: each segment carries a proximal and a distal marker, both with
# their x-axis pointing distally along the segment and z out of the back of
# the hand. A joint's angles are those of its distal segment relative to its
# proximal segment. handedness: right (y of a marker points radially).
# limits_deg: anatomical ranges (deg, relative to the resting pose) used by the
# joint-limit prior of the bundle adjustment (SPEC §7); not used to clip angles.
name: right_hand
handedness: right
hand_frame:            # CS_hand of the vector methods (SPEC §4.6)
  x_segment: MC3       # x = unit(V_MC3), origin at MC3's proximal marker
  plane_segment: MC4   # z = unit(V_MC4 x V_MC3) (right hand; mirrored for left)
segments:
  MC1: {ray: thumb, proximal: 0, distal: 1}
  PP1: {ray: thumb, proximal: 2, distal: 3}
  DP1: {ray: thumb, proximal: 4, distal: 5}
  MC2: {ray: index, proximal: 6, distal: 7}
  PP2: {ray: index, proximal: 8, distal: 9}
  MP2: {ray: index, proximal: 10, distal: 11}
  DP2: {ray: index, proximal: 12, distal: 13}
  MC3: {ray: middle, proximal: 14, distal: 15}
  PP3: {ray: middle, proximal: 16, distal: 17}
  MP3: {ray: middle, proximal: 18, distal: 19}
  DP3: {ray: middle, proximal: 20, distal: 21}
  MC4: {ray: ring, proximal: 22, distal: 23}
  PP4: {ray: ring, proximal: 24, distal: 25}
  MP4: {ray: ring, proximal: 26, distal: 27}
  DP4: {ray: ring, proximal: 28, distal: 29}
  MC5: {ray: little, proximal: 30, distal: 31}
  PP5: {ray: little, proximal: 32, distal: 33}
  MP5: {ray: little, proximal: 34, distal: 35}
  DP5: {ray: little, proximal: 36, distal: 37}
  FA: {ray: forearm, proximal: 38, distal: 39}
joints:
  - {name: thumb_TMCJ, proximal: MC2, distal: MC1, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-25, 50], rad_uln: [-25, 50], self_rot: [-40, 40]}}
  - {name: thumb_MPJ, proximal: MC1, distal: PP1, dofs: [flex_ext],
     limits_deg: {flex_ext: [-20, 70], rad_uln: [-20, 20], self_rot: [-25, 25]}}
  - {name: thumb_IPJ, proximal: PP1, distal: DP1, dofs: [flex_ext],
     limits_deg: {flex_ext: [-25, 90], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: index_MCPJ, proximal: MC2, distal: PP2, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-35, 100], rad_uln: [-30, 30], self_rot: [-20, 20]}}
  - {name: index_PIPJ, proximal: PP2, distal: MP2, dofs: [flex_ext],
     limits_deg: {flex_ext: [-15, 115], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: index_DIPJ, proximal: MP2, distal: DP2, dofs: [flex_ext],
     limits_deg: {flex_ext: [-20, 95], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: middle_MCPJ, proximal: MC3, distal: PP3, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-35, 100], rad_uln: [-30, 30], self_rot: [-20, 20]}}
  - {name: middle_PIPJ, proximal: PP3, distal: MP3, dofs: [flex_ext],
     limits_deg: {flex_ext: [-15, 115], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: middle_DIPJ, proximal: MP3, distal: DP3, dofs: [flex_ext],
     limits_deg: {flex_ext: [-20, 95], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: ring_MCPJ, proximal: MC4, distal: PP4, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-35, 100], rad_uln: [-30, 30], self_rot: [-20, 20]}}
  - {name: ring_PIPJ, proximal: PP4, distal: MP4, dofs: [flex_ext],
     limits_deg: {flex_ext: [-15, 115], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: ring_DIPJ, proximal: MP4, distal: DP4, dofs: [flex_ext],
     limits_deg: {flex_ext: [-20, 95], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: little_MCPJ, proximal: MC5, distal: PP5, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-35, 100], rad_uln: [-30, 30], self_rot: [-20, 20]}}
  - {name: little_PIPJ, proximal: PP5, distal: MP5, dofs: [flex_ext],
     limits_deg: {flex_ext: [-15, 115], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: little_DIPJ, proximal: MP5, distal: DP5, dofs: [flex_ext],
     limits_deg: {flex_ext: [-20, 95], rad_uln: [-15, 15], self_rot: [-20, 20]}}
  - {name: wrist, proximal: FA, distal: MC3, dofs: [flex_ext, rad_uln],
     limits_deg: {flex_ext: [-85, 85], rad_uln: [-35, 30], self_rot: [-30, 30]}}
