import sys,re
pid=sys.argv[1]
cls={}
cur=None
for line in open(f'/proc/{pid}/smaps'):
    m=re.match(r'^([0-9a-f]+)-([0-9a-f]+) (\S+) \S+ \S+ \S+\s*(.*)$', line)
    if m:
        a,b=int(m.group(1),16),int(m.group(2),16); name=m.group(4).strip()
        size=b-a
        if name=='': kind='anon-%s'%('64M-arena' if size>=60<<20 or (a % (64<<20)==0) else 'other')
        elif name.startswith('['): kind=name
        else: kind='file:'+name.split('/')[-1]
        cur=kind; cls.setdefault(cur,[0,0,0])
        cls[cur][0]+=size; cls[cur][2]+=1
    elif line.startswith('Rss:') and cur:
        cls[cur][1]+=int(line.split()[1])*1024
tot=0
for k,(v,r,n) in sorted(cls.items(), key=lambda x:-x[1][1]):
    if r>256<<10: print(f'{k:30s} n={n:4d} virt={v/2**20:8.1f} MiB rss={r/2**20:7.1f} MiB')
    tot+=r
print('total rss', round(tot/2**20,1))
