import numpy as np, os, sys
rng=np.random.default_rng(7)
def rot(maxdeg):
    a=np.radians(rng.uniform(-maxdeg,maxdeg,3))
    cx,cy,cz=np.cos(a); sx,sy,sz=np.sin(a)
    Rx=np.array([[1,0,0],[0,cx,-sx],[0,sx,cx]]);Ry=np.array([[cy,0,sy],[0,1,0],[-sy,0,cy]]);Rz=np.array([[cz,-sz,0],[sz,cz,0],[0,0,1]])
    return Rz@Ry@Rx
for name,maxdeg,tmax,mode in [('full45',45,0.5,'same'),('full10',10,0.5,'same'),('crop0',0,0.5,'orig')]:
    for p in sorted(os.listdir('base')):
        src=np.load(f'base/{p}/src.npy'); tgt=np.load(f'base/{p}/tgt.npy'); T=np.load(f'base/{p}/transform.npy')
        out=f'{name}/{p}'; os.makedirs(out,exist_ok=True)
        if mode=='same':
            R=rot(maxdeg); t=rng.uniform(-tmax,tmax,3)
            src2=src; tgt2=(src@R.T+t+np.clip(rng.normal(0,0.01,src.shape),-0.05,0.05))
            T2=np.eye(4); T2[:3,:3]=R; T2[:3,3]=t
        else:
            # keep cropped clouds, remove rotation: move target back by R^T, keep translation only
            R=T[:3,:3]; t=T[:3,3]
            tgt2=(tgt-t)@R + t  # R^T (tgt - t) + t : target = src + t
            src2=src; T2=np.eye(4); T2[:3,3]=t
        np.save(f'{out}/src.npy',src2.astype(np.float32)); np.save(f'{out}/tgt.npy',tgt2.astype(np.float32)); np.save(f'{out}/transform.npy',T2.astype(np.float32))
