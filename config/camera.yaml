# The polarization camera's nodes (polsun_camera), read by both:
#   ros2 run polsun_camera camera_sim --ros-args --params-file config/camera.yaml
#   ros2 run polsun_camera camera --ros-args --params-file config/camera.yaml
# One `/**` section, as config/polsun.yaml: a node takes the parameters it declares and ignores
# the rest. Angles in degrees (the *_deg names). Every parameter: docs/parameters.md.
/**:
  ros__parameters:
    # -- the camera head (camera) --
    camera_frame_id: polsun_camera   # the outputs' frame; "" = each image's own
    block_size: 12                   # superpixels per block side
    # Sony IMX250MZR: 90 45 / 135 0, counting counter-clockwise on the displayed image
    layout_deg: [90.0, 45.0, 135.0, 0.0]
    angle_direction: counter_clockwise
    reverse_x: false                 # the camera's ReverseX / ReverseY readout
    reverse_y: false
    saturation_dn: 4095.0            # a 12-bit camera in mono16 (0 = the encoding's top code)
    mask_file: ""                    # PNG of the camera's size, nonzero = excluded

    # -- the simulated camera (camera_sim): the seed's rooftop on a July morning --
    latitude_deg: 34.144722
    longitude_deg: 108.546667
    altitude_m: 400.0
    sim_start_time: "2015-07-07T00:00:00Z"   # "" = now, frames at their wall-clock stamps
    frame_rate_hz: 2.0
    lens: fisheye
    image_width: 2448
    image_height: 2048
    lens_field_of_view_deg: 185.0
    field_of_view_deg: 180.0         # the lens's field stop
    sky_model: rayleigh
    bit_depth: 12
