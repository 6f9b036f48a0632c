import csv,sys,math
# compare robust rows across runs: per case-time completed + nmse + compute share
runs=sys.argv[1:]
data={}
for r in runs:
    for row in csv.DictReader(open(f'/tmp/rb2/{r}/family.csv')):
        if row['source']!='robust': continue
        k=(row['surface'],row['dip'],int(float(row['scan_time_s'])))
        data.setdefault(k,{})[r]=row
print('case'.ljust(28)+''.join(r.rjust(22) for r in runs))
agg={r:[] for r in runs}; share={r:[] for r in runs}; comp={r:0 for r in runs}
for k in sorted(data):
    line=f"{k[0]} {k[1]} {k[2]}".ljust(28)
    for r in runs:
        row=data[k].get(r)
        if not row: line+='-'.rjust(22); continue
        c=row['completed']=='true'
        sh=float(row['mean_compute_s'])/float(row['budget_s']) if row['mean_compute_s'] else float('nan')
        if c: comp[r]+=1; share[r].append(sh)
        line+=(f"{float(row['nmse']):.2e} {100*sh:4.1f}%" if c else f"abort@{row['abort_line']} {100*sh:4.1f}%").rjust(22)
    print(line)
# geo-mean nmse ratio vs first run where both complete
base=runs[0]
for r in runs:
    rs=[math.log(float(data[k][r]['nmse'])/float(data[k][base]['nmse'])) for k in data if r in data[k] and base in data[k] and data[k][r]['completed']=='true' and data[k][base]['completed']=='true']
    print(r, 'completed',comp[r],'geo nmse ratio vs',base, "%.3f"%math.exp(sum(rs)/len(rs)) if rs else '-', 'n',len(rs), 'max share %.1f%% median %.1f%%'%(100*max(share[r]),100*sorted(share[r])[len(share[r])//2]) if share[r] else '')
