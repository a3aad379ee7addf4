# The polsun sensor head and its nodes' settings, read by every polsun node:
#   ros2 run polsun_driver driver --ros-args --params-file config/polsun.yaml
# One `/**` section: a node takes the parameters it declares and ignores the rest. (A
# node-name section would outrank `-p name:=value` on the command line, surprising users.)
# Angles in degrees (the *_deg names); mounts follow the seed's eq. (10): λ = azimuth about the
# head's z axis from its x axis (counter-clockwise), θ = elevation above the head's XY plane
# (θ = 90 looks at the head's zenith).
/**:
  ros__parameters:
    # -- the head (driver and estimator) --
    frame_id: polsun_head
    sensor_ids: [0, 1, 2, 3, 4, 5]
    mount_azimuth_deg: [0.0, 0.0, 72.0, 144.0, 216.0, 288.0]
    mount_elevation_deg: [90.0, 60.0, 60.0, 60.0, 60.0, 60.0]
    unit_angle_deg: 45.0        # one for all sensors, or a list of one per sensor
    # 1σ of each log-amplifier voltage (V): the simulator's noise and the estimator's model.
    voltage_noise_stddev: 0.002 # or a list of one per sensor

    # -- driver --
    source: sim                 # can | log | sim
    can_interface: socketcan
    can_channel: can0
    dbc_file: ""                # empty = the installed config/polsun.dbc
    # simulated head: the seed's rooftop, 108°32′48″E 34°8′41″N, on a July morning
    rate_hz: 10.0
    sky_model: rayleigh
    latitude_deg: 34.144722
    longitude_deg: 108.546667
    altitude_m: 400.0
    sim_start_time: "2015-07-07T00:00:00Z"

    # -- estimator --
    solver: ml                  # seed_lsq | eigen | ml
    # berry | rayleigh = the sky fit (docs/sky.md); "" = the single-scattering estimator, the
    # fastest (a head at 1 kHz), with its degree gate min_degree_of_polarization
    fit_sky_model: berry
