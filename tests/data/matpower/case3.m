function mpc = case3
% A 3-bus case written by hand for the loader tests.
mpc.version = '2';
mpc.baseMVA = 100;
%% bus data
%	bus_i	type	Pd	Qd	Gs	Bs	area	Vm	Va	baseKV	zone	Vmax	Vmin
mpc.bus = [
	1	3	0	0	0	0	1	1.02	0	400	1	1.05	0.95;
	2	1	150	40	0	0	1	1	0	400	1	1.05	0.95;
	3	2	50	10	0	20	1	1	0	400	1	1.05	0.95;
];
%% generator data
%	bus	Pg	Qg	Qmax	Qmin	Vg	mBase	status	Pmax	Pmin
mpc.gen = [
	1	0	0	300	-300	1.02	100	1	400	0;
	3	80	0	100	-100	1.01	100	1	100	0;
];
%% branch data
%	fbus	tbus	r	x	b	rateA	rateB	rateC	ratio	angle	status	angmin	angmax
mpc.branch = [
	1	2	0.01	0.08	0.10	0	0	0	0	0	1	-360	360;
	2	3	0.02	0.10	0.05	0	0	0	0	0	1	-360	360;
	1	3	0.01	0.09	0.08	0	0	0	0.98	0	1	-360	360;
];
