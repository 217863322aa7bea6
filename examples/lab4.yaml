# A four-drone lab for rehearsal: safeswarm deploy --swarm examples/lab4.yaml --policy pretrained:static --sim
# For a real flight: radio:// URIs, your mocap system and hostname, your rigid-body names.
scenario: static
mocap: {system: mock}
policy_hz: 25
max_speed: 1.0
geofence: {low: [-4.0, -4.0, 0.0], high: [4.0, 4.0, 2.0]}
drones:
  - {uri: sim://1, model: cf2x_L250, body: cf1, pad: pad1}
  - {uri: sim://2, model: cf2x_L250, body: cf2, pad: pad2}
  - {uri: sim://3, model: cf2x_L250, body: cf3, pad: pad3}
  - {uri: sim://4, model: cf2x_L250, body: cf4, pad: pad4}
obstacles:
  - {kind: cylinder, pose: [0.0, 0.0], radius: 0.25, height: 2.0}
  - {kind: cylinder, pose: [1.5, -1.0], radius: 0.2, height: 2.2}
