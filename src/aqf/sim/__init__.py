"""The MuJoCo ObjectNav simulator: procedural apartments, robot kinematics and swept collisions,
offscreen camera rendering, the expert, closed-loop scenarios and probe scenes, and the visual domains
(``train`` and the held-out ``shifted``)."""
