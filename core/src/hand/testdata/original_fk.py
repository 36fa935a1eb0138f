# Numpy transcription of the original DexDeform hand kinematics (mpm/hand.py: HandSimulator.__init__
# geometry set-up and hand_forward_kinematics), driven by the original parser, for cross-checking only.
import json, sys
import numpy as np
sys.path.insert(0, '/tmp/orig')
from mpm.mujoco_parser import prepare, JOINTS, DEFAULT_INITIAL_QPOS

def rotx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1,0,0],[0,c,-s],[0,s,c]])
def euler_sxyz(a, b, c):
    def Rx(t): return rotx(t)
    def Ry(t):
        C, S = np.cos(t), np.sin(t); return np.array([[C,0,S],[0,1,0],[-S,0,C]])
    def Rz(t):
        C, S = np.cos(t), np.sin(t); return np.array([[C,-S,0],[S,C,0],[0,0,1]])
    return Rz(c) @ Ry(b) @ Rx(a)
def aa2mat(v):
    th = np.linalg.norm(v)
    if th < 1e-12: return np.eye(3)
    k = v / th; K = np.array([[0,-k[2],k[1]],[k[2],0,-k[0]],[-k[1],k[0],0]])
    return np.eye(3) + np.sin(th)*K + (1-np.cos(th))*K@K

def hand_fk(filename, scale, pos, rot, q):
    root_info, sc, joint_info, geoms = prepare(filename, scale=scale)
    base_pose = np.eye(4); base_pose[:3,:3] = euler_sxyz(*rot); base_pose[:3,3] = pos
    body_parent, body_mats, body2joint = [], [], []
    for i in range(5):
        idx = 0
        for t, index in sc["inds"][i]:
            body_parent.append(idx)
            if t != "joint_idx":
                body_mats.append(sc["mats"][i][index]); body2joint.append(None)
            else:
                body_mats.append(None); body2joint.append(index)
            idx += 1
    jpos = [ji[0] for ji in joint_info]; jax = [ji[1] for ji in joint_info]
    T = []
    for j in range(24):
        m = np.eye(4); m[:3,:3] = aa2mat(jax[j]*q[j]); m[:3,3] = jpos[j]; T.append(m)
    joint_poses = [None]*24
    for parent, bm, ji in zip(body_parent, body_mats, body2joint):
        if parent == 0: base = base_pose
        if bm is not None: base = base @ bm
        else:
            base = base @ T[ji]; joint_poses[ji] = base
    out = []
    for g in geoms["col"]:
        if "forearm" in g.parent_name: continue
        mat = g.matrix.copy()
        if g.data['type'] == 'capsule':
            mat[:3,:3] = mat[:3,:3] @ rotx(np.pi/2)
        gm = joint_poses[JOINTS.index(g.parent_name)] @ mat
        out.append(dict(type=g.data['type'], size=g.data['size'], pos=gm[:3,3].tolist(), R=gm[:3,:3].tolist()))
    return out

cfg = json.loads(sys.argv[1])
res = []
for h in cfg:
    q = list(DEFAULT_INITIAL_QPOS.values()) if h['qpos'] == 'default' else ([0.0]*24 if h['qpos'] == 'zero' else h['qpos'])
    fn = f"shadow/{h['side']}_hand/shadow_hand.xml"
    res.append(hand_fk(fn, h['scale'], h['pos'], h['rot'], q))
print(json.dumps(res))
