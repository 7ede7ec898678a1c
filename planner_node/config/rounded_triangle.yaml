# A triangle with one corner rounded by an arc through a point; psi swings along the lines.
name: rounded_triangle
start: [0.0, 0.0, 0.0]
segments:
  - line: {to: [0.06, 0.0], psi: 0.2}
  - arc: {via: [0.075, 0.02], to: [0.06, 0.04]}
  - line: {from: [0.06, 0.04], to: [0.0, 0.0], psi: 0.0}
laps: 1
hold: 0.5
limits: {v_max: 0.2, a_max: 2.0}
