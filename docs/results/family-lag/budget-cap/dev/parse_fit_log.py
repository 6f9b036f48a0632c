import re,sys,statistics as st
ansi=re.compile(r'\x1b\[[0-9;]*m')
fits=[]
for ln in open(sys.argv[1]):
    ln=ansi.sub('',ln)
    if 'sqdm_fit' not in ln: continue
    d=dict(re.findall(r'(\w+)=([^ ]+)',ln.split(' trace=')[0]))
    tr=eval(ln.split(' trace=')[1].strip().split(' fit')[0]) if ' trace=' in ln else []
    d['trace']=tr; fits.append(d)
print("fits",len(fits))
def q(xs,p): xs=sorted(xs); return xs[min(len(xs)-1,int(p*len(xs)))] if xs else float('nan')
ev=[int(f['evals']) for f in fits]; ms=[float(f['optimiser_ms']) for f in fits]
print("evals median/p90/max", q(ev,.5),q(ev,.9),max(ev), " optimiser ms median/p90/max %.1f %.1f %.1f"%(q(ms,.5),q(ms,.9),max(ms)))
print("ms per eval median %.3f"%q([m/e for m,e in zip(ms,ev) if e],.5))
print("converged",sum(f['converged']=='true' for f in fits),"capped",sum(f.get('capped')=='true' for f in fits),"deadline",sum(f['deadline_hit']=='true' for f in fits))
# warm fits: line>=3
warm=[f for f in fits if f['line'].isdigit() and int(f['line'])>=3 and len(f['trace'])>1]
print("warm fits",len(warm))
for tol in [1.0,0.1,0.01]:
    need=[]
    for f in warm:
        t=f['trace']; fin=t[-1]
        k=next(i for i,v in enumerate(t) if v-fin<=tol)
        need.append(k)
    print(f"evals to within {tol} nats of the fit's final NLML: median {q(need,.5)} p90 {q(need,.9)} max {max(need)}")
tot=[f['trace'][0]-f['trace'][-1] for f in warm]
print("total NLML gain of warm fits: median %.2f p90 %.2f"%(q(tot,.5),q(tot,.9)))
for K in [1,2,3,5,8,10,15,20,30,50]:
    g=[ (f['trace'][min(K,len(f['trace'])-1)]-f['trace'][-1]) for f in warm]
    print(f"  after {K:2d} evals: NLML above final median {q(g,.5):.3f} p90 {q(g,.9):.3f}")
