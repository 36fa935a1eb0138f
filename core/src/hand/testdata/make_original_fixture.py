"""Regenerate original_colliders.json: every task's initial collider poses as the original DexDeform
computes them (its own MJCF parser `mpm/mujoco_parser.py` + the numpy transcription of
`hand_forward_kinematics` in original_fk.py). Needs numpy and a checkout of sizhe-li/DexDeform laid out
as in original_fk.py (/tmp/orig/mpm/...). Initial poses: mpm/assets/env_cfgs/*.yml (MANIPULATORS).

    python3 make_original_fixture.py > original_colliders.json
"""
import json, math, subprocess, os
HERE = os.path.dirname(os.path.abspath(__file__))
tasks = {  # from the yml files
 'folding': (2.5, [('right', [0.5,0.2,0.3], [0,0,0], 'default')]),
 'wrap': (2.0, [('right', [0.5,0.30,0.0], [0,0,0], 'default')]),
 'flip': (2.5, [('right', [0.5,0.30,0.3], [0,0,math.pi], 'default')]),
 'bun': (2.5, [('left', [0.57,0.1,1.20], [-math.pi/9, math.pi, math.pi], 'zero'),
               ('right', [0.67,-0.20,0.17], [-math.pi/4, 0., math.pi/2], [0.2, -0.2, 0.2617542841421349, 0.83880515005365824, 0.3, 0.1948, 0.21258463053436208, 0.10604584785514, 0.3657113285761675, 0.33434711186408567, -0.0614268037875808, -0.010418013110735702, 0.1854599876476405, 0.005664391730251587, -0.0001299600476583228, 0.1516427879119035, 0.29273692791801315, 0.34361568585922564, 0.19359263235167584, 0.80472, 0.949, 0.10948207068069227, -0.0105, -0.0])]),
 'rope': (2.0, [('left', [0.35,0.35,0.9], [math.pi/9, math.pi, 0.], 'default'), ('right', [0.7,0.35,0.1], [math.pi/9,0.,0.], 'default')]),
 'dumpling': (2.5, [('left', [0.5,0.1,1.2], [-math.pi/9, math.pi, math.pi], 'zero'),
   ('right', [0.5,0.05,0.0], [0,0,0], [-0.0635513381697532, -0.65, 0.07595238814420188, 0.27362140359510223, 0.5433320680944523, 0.42101695224639024, 0.1458968624744204, 0.34438691673783023, 0.5988889059436081, 0.4224534142578617, -0.14923823415216547, 0.4039323766428185, 0.5560819024704429, 0.3989993457460061, -2.8252638757156296e-07, -0.13838177692230297, 0.3780771152420202, 0.6223429446778104, 0.39481753526750685, 0.9782132767883355, 0.656993690861115, 0.2089999258987363, -0.07157630743113352, 0.24202605518437664])]),
}
out = {}
for t, (scale, hands) in tasks.items():
    cfg = [dict(side=s, scale=scale, pos=p, rot=r, qpos=q) for s, p, r, q in hands]
    orig = json.loads(subprocess.check_output(['python3', os.path.join(HERE, 'original_fk.py'), json.dumps(cfg)]))
    out[t] = [[dict(type=c['type'], size=[round(v, 9) for v in c['size']], pos=[round(v, 9) for v in c['pos']],
                    R=[[round(v, 9) for v in row] for row in c['R']]) for c in h] for h in orig]
print(json.dumps(out, separators=(',', ':')))
