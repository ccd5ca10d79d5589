import numpy as np, json, os
d=json.load(open('base.json'))
def nn(a,b):
    D=((a[:,None,:]-b[None,:,:])**2).sum(-1); return np.sqrt(D.min(1))
def auc(score,y):
    # prob that a random positive has a higher score than a random negative
    pos=score[y==1]; neg=score[y==0]
    if len(pos)==0 or len(neg)==0: return float('nan')
    return (pos[:,None]>neg[None,:]).mean()+0.5*(pos[:,None]==neg[None,:]).mean()
res=[];shares=[]
for p in d['pairs']:
    name=p['name']; src=np.load(f'base/{name}/src.npy'); tgt=np.load(f'base/{name}/tgt.npy'); T=np.load(f'base/{name}/transform.npy')
    y=(nn(src@T[:3,:3].T+T[:3,3],tgt)<0.05).astype(int)
    P=np.array(p['model_pose']); dm=nn(src@P[:3,:3].T+P[:3,3],tgt)
    Pi=np.array(p['icp_pose']); di=nn(src@Pi[:3,:3].T+Pi[:3,3],tgt)
    res.append((auc(-dm,y),auc(-di,y), p['model']['error_r_deg'])); shares.append(y.mean())
r=np.array(res); print('overlap share', np.mean(shares)); print('AUC of -distance after model pose %.3f, after ICP pose %.3f'%(np.nanmean(r[:,0]),np.nanmean(r[:,1])))
for a,b,e in res: print('%.3f %.3f %.1f'%(a,b,e))
