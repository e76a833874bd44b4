<?xml version="1.0"?>
<!--
  snakefly_quad: a generic ~1 kg quadrotor X, AirSim's default multirotor ("Generic Quad").

  Sources (every number below comes from one of these; see docs/vehicle.md for the derivations):
  [A1] microsoft/AirSim AirLib/include/vehicles/multirotor/MultiRotorParams.hpp, setupFrameGenericQuad():
       mass 1.0 kg, 4 arms of 0.2275 m, motor assembly 0.055 kg each, body box 0.180 x 0.110 x 0.040 m,
       rotor_z 0.025 m, inertia = box (mass - 4 x 0.055 kg) + 4 point masses at the rotors
       (computeInertiaMatrix); linear_drag_coefficient = 1.3 / 4 = 0.325.
  [A2] microsoft/AirSim AirLib/include/vehicles/multirotor/RotorParams.hpp: GWS 9x5 propeller,
       C_T 0.109919, C_P 0.040164, max 6396.667 rpm, diameter 0.2286 m, height 0.01 m ->
       max thrust 4.179446 N, max torque 0.055562 N m per rotor; control filter time constant 0.005 s.
  [A3] microsoft/AirSim AirLib/include/vehicles/multirotor/MultiRotorPhysicsBody.hpp createDragVertices()
       and AirLib/include/physics/FastPhysicsEngine.hpp getDragWrench(): per body axis
       F = -rho * (A * C / 2) * v * |v|, A = body face + 4 rotor discs/sections (AirSim's formula).

  Frames: JSBSim structural frame for locations (x aft, y right, z up, metres here); BODY frame for
  force directions (x forward, y right, z down), so (0, 0, -1) is "up" (rotor thrust).
  Rotor forces and the yaw moment are set from Python every step (sim/vehicle.py), which also models
  the rotor speed lag and thrust ~ omega^2. Body drag is computed here, inside JSBSim's integration.
  Rotor order is PX4's / AirSim's quad X: 0 front-right CCW, 1 rear-left CCW, 2 front-left CW,
  3 rear-right CW. Arm projection a = 0.2275 / sqrt(2) = 0.160867 m.
-->
<fdm_config name="snakefly_quad" version="2.0" release="BETA">
  <fileheader>
    <author>snakefly</author>
    <description>Generic 1 kg quadrotor X after AirSim's default multirotor</description>
  </fileheader>

  <metrics>
    <!-- Reference values only: all aerodynamics below are dimensional, these are not used in them. -->
    <wingarea unit="M2">0.0198</wingarea>
    <wingspan unit="M">0.455</wingspan>
    <chord unit="M">0.18</chord>
    <htailarea unit="M2">0</htailarea>
    <htailarm unit="M">0</htailarm>
    <vtailarea unit="M2">0</vtailarea>
    <vtailarm unit="M">0</vtailarm>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>

  <mass_balance>
    <!-- [A1] computeInertiaMatrix: box 0.78 kg (0.18 x 0.11 x 0.04 m) + 4 x 0.055 kg at
         (+-0.160867, +-0.160867, 0.025) m. -->
    <ixx unit="KG*M2">0.0067211875</ixx>
    <iyy unit="KG*M2">0.0080406875</iyy>
    <izz unit="KG*M2">0.014278875</izz>
    <ixy unit="KG*M2">0</ixy>
    <ixz unit="KG*M2">0</ixz>
    <iyz unit="KG*M2">0</iyz>
    <emptywt unit="KG">1.0</emptywt>  <!-- [A1] params.mass = 1.0 kg -->
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </mass_balance>

  <ground_reactions>
    <!-- Four landing legs (snakefly's choice; AirSim has none): 0.06 m below the CG at the corners of a
         0.2 m square. Stiffness gives 5 mm static deflection (4 x 490 N/m for 9.81 N), damping is about
         critical (2 sqrt(k m) / 4 = 22 N s/m per leg). -->
    <contact type="STRUCTURE" name="LEG_FR">
      <location unit="M"><x>-0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEG_RL">
      <location unit="M"><x>0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEG_FL">
      <location unit="M"><x>-0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEG_RR">
      <location unit="M"><x>0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <!-- Rotor tips and the top of the body, so a tipped-over or inverted vehicle rests on the floor
         instead of sinking through it. -->
    <contact type="STRUCTURE" name="TIP_FR">
      <location unit="M"><x>-0.1609</x><y>0.1609</y><z>0.025</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TIP_RL">
      <location unit="M"><x>0.1609</x><y>-0.1609</y><z>0.025</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TIP_FL">
      <location unit="M"><x>-0.1609</x><y>-0.1609</y><z>0.025</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TIP_RR">
      <location unit="M"><x>0.1609</x><y>0.1609</y><z>0.025</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TOP">
      <location unit="M"><x>0</x><y>0</y><z>0.04</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">490</spring_coeff><damping_coeff unit="N/M/SEC">22</damping_coeff>
    </contact>
  </ground_reactions>

  <external_reactions>
    <!-- One thrust force per rotor at its hub, along body -z; magnitude (lbf) set by sim/vehicle.py.
         Hub locations: [A1] initializeRotorQuadX, 0.025 m above the CG. -->
    <force name="rotor0" frame="BODY">
      <location unit="M"><x>-0.160867</x><y>0.160867</y><z>0.025</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor1" frame="BODY">
      <location unit="M"><x>0.160867</x><y>-0.160867</y><z>0.025</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor2" frame="BODY">
      <location unit="M"><x>-0.160867</x><y>-0.160867</y><z>0.025</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="rotor3" frame="BODY">
      <location unit="M"><x>0.160867</x><y>0.160867</y><z>0.025</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <!-- Sum of the rotors' drag torques about body z (FRD: positive = yaw right); magnitude (lbf ft) set
         by sim/vehicle.py. -->
    <moment name="rotor_yaw" frame="BODY">
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
  </external_reactions>

  <propulsion/>

  <flight_control name="none"/>

  <aerodynamics>
    <!-- [A3] Quadratic body drag per body axis: F = -rho * Kd * v * |v|, Kd = A * C / 2 with C = 0.325,
         A_x = 0.11*0.04 + 4*pi*0.2286*0.01, A_y = 0.18*0.04 + 4*pi*0.2286*0.01,
         A_z = 0.18*0.11 + 4*pi*0.2286^2 (AirSim's own formula, which uses pi D^2 for a rotor disc).
         Kd_x = 0.0053831 m2 = 0.057943 ft2, Kd_y = 0.0058381 m2 = 0.062841 ft2,
         Kd_z = 0.10993 m2 = 1.18328 ft2.  rho in slug/ft3, v in ft/s -> lbf. -->
    <axis name="X">
      <function name="aero/force/drag_x_lbs">
        <product>
          <value>-0.057943</value>
          <property>atmosphere/rho-slugs_ft3</property>
          <property>velocities/u-aero-fps</property>
          <abs><property>velocities/u-aero-fps</property></abs>
        </product>
      </function>
    </axis>
    <axis name="Y">
      <function name="aero/force/drag_y_lbs">
        <product>
          <value>-0.062841</value>
          <property>atmosphere/rho-slugs_ft3</property>
          <property>velocities/v-aero-fps</property>
          <abs><property>velocities/v-aero-fps</property></abs>
        </product>
      </function>
    </axis>
    <axis name="Z">
      <function name="aero/force/drag_z_lbs">
        <product>
          <value>-1.18328</value>
          <property>atmosphere/rho-slugs_ft3</property>
          <property>velocities/w-aero-fps</property>
          <abs><property>velocities/w-aero-fps</property></abs>
        </product>
      </function>
    </axis>
    <!-- No aerodynamic moments (AirSim's box faces give none either); declared so that JSBSim knows the
         moment axes and does not print a notice about its default. -->
    <axis name="ROLL">
      <function name="aero/moment/roll_lbsft"><value>0</value></function>
    </axis>
  </aerodynamics>
</fdm_config>
