# Would choosing between the model's pose and ICP's by a trimmed alignment score help?
import json, sys, numpy as np
d = json.load(open(sys.argv[1])); root = sys.argv[2]; keep = float(sys.argv[3]) if len(sys.argv) > 3 else 0.7
def score(P, src, tgt):
    m = src @ P[:3, :3].T + P[:3, 3]
    D = np.sqrt(((m[:, None, :] - tgt[None, :, :]) ** 2).sum(-1).min(1))
    D.sort(); return D[: int(keep * len(D))].mean()
from math import acos, degrees
def err(P, T):
    R = T[:3, :3].T @ P[:3, :3]; return degrees(acos(max(-1, min(1, (np.trace(R) - 1) / 2))))
ch, em, ei, eb = [], [], [], []
for p in d['pairs']:
    src = np.load(f"{root}/{p['name']}/src.npy"); tgt = np.load(f"{root}/{p['name']}/tgt.npy")
    M = np.array(p['model_pose']); I = np.array(p['icp_pose'])
    pick_icp = score(I, src, tgt) < score(M, src, tgt)
    em.append(p['model']['error_r_deg']); ei.append(p['icp']['error_r_deg'])
    eb.append(ei[-1] if pick_icp else em[-1]); ch.append(pick_icp)
print('model %.2f icp %.2f selected %.2f (icp chosen %d/%d) oracle-best %.2f' % (np.mean(em), np.mean(ei), np.mean(eb), sum(ch), len(ch), np.mean(np.minimum(em, ei))))
